"""Close tracer pairs solved fiber by fiber: a coloured nonlinear Gauss-Seidel sweep.

The split coupling (`hairfield.charged`) freezes the far Coulomb field between full
evaluations and keeps the close tracer pairs (within ``near_radius``) exact inside the
rod minimisation. Those pairs join neighbouring fibers, so that inner problem is
coupled; as one L-BFGS problem over thousands of fibers it costs the iterations of
the slowest fiber for all of them (measured on a 4,096-fiber half scalp: 80-160
iterations of the whole set, 1-1.5 min per outer iteration, and 20 min projected for
65,000 fibers).

Here the fibers are coloured so that no two fibers of one colour share a close pair
(`fiber_colouring`, greedy). One sweep minimises the fibers colour after colour, each
fiber on its own with the compiled per-fiber L-BFGS of `hairfield.rod.statics` and its
partners on other fibers held at their latest positions:

    U_f(x_f) = U_rod,f + U_barrier,f - F_dead . x_f
               + k sum_(i in f, j not in f, (i, j) close) q_i q_j G_a(|p_i - p_j|)
               + k sum_(i < j, both in f) q_i q_j G_a(|p_i - p_j|)

(`near_pairs_fiber`; G_a the regularised kernel of `hairfield.coulomb`). The last sum
is the fiber's whole own field, not only its close pairs: it moves with the fiber
(`self_forces` takes it out of the caller's frozen field). Fibers of one colour do not
interact through the listed pairs, so each colour step is an exact block minimisation
of the inner energy and the sweep cannot raise it (block Gauss-Seidel); repeated
sweeps reach the inner minimum. A fiber whose residual is already below the tolerance
is not touched again. Fibers coupled to each other along their length (two hanging
side by side) converge slowly this way; the few left after `CLUMP_AFTER` sweeps are
minimised together with scipy's L-BFGS (`_clump`).

Why our own kernel: the per-fiber solver of `hairfield.rod.statics` is compiled numba
code that runs without the GIL in threads; the pair sums have to live inside its
energy evaluation, which no library offers.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import numba
import numpy as np
from numpy.typing import NDArray

from hairfield.loads.pairs import pair_factor
from hairfield.loads.protocol import NodeLoad

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]



@numba.njit(cache=True, inline="always")
def _field_term(pos, i, j, qj, a):  # type: ignore[no-untyped-def]
    """q_j g_a(r) (p_i - p_j): tracer j's field at tracer i over k, as three floats."""
    dx = pos[i, 0] - pos[j, 0]
    dy = pos[i, 1] - pos[j, 1]
    dz = pos[i, 2] - pos[j, 2]
    _, small_g = pair_factor(dx, dy, dz, a)
    w = qj * small_g
    return w * dx, w * dy, w * dz


@numba.njit(cache=True, inline="always")
def _store_field_sum(out, pos, q, a, kc, i, idx, lo, hi, listed):  # type: ignore[no-untyped-def]
    """out[i] = k q_i sum_j q_j g_a(r_ij) (p_i - p_j), the force on tracer i, N.

    j runs over idx[lo:hi] when listed, else over range(lo, hi) without i.
    """
    fx = 0.0
    fy = 0.0
    fz = 0.0
    for k in range(lo, hi):
        j = idx[k] if listed else k
        if j == i:
            continue
        ex, ey, ez = _field_term(pos, i, j, q[j], a)
        fx += ex
        fy += ey
        fz += ez
    out[i, 0] = kc * q[i] * fx
    out[i, 1] = kc * q[i] * fy
    out[i, 2] = kc * q[i] * fz


@numba.njit(cache=True, parallel=True)
def self_forces(tr_off, pos, q, a, kc):  # type: ignore[no-untyped-def]
    """(M, 3) force on every tracer from the other tracers of its own fiber, N (all pairs)."""
    m = pos.shape[0]
    out = np.zeros((m, 3))
    none = np.zeros(0, dtype=np.int64)
    for f in numba.prange(tr_off.shape[0] - 1):
        for i in range(tr_off[f], tr_off[f + 1]):
            _store_field_sum(out, pos, q, a, kc, i, none, tr_off[f], tr_off[f + 1], False)
    return out


@numba.njit(cache=True)
def _neighbours(adj_off, adj, fibers):  # type: ignore[no-untyped-def]
    """All partner fibers of `fibers` (with repeats), int64."""
    n = 0
    for f in fibers:
        n += adj_off[f + 1] - adj_off[f]
    out = np.empty(n, dtype=np.int64)
    k = 0
    for f in fibers:
        for p in range(adj_off[f], adj_off[f + 1]):
            out[k] = adj[p]
            k += 1
    return out


@numba.njit(cache=True, parallel=True)
def _fiber_cross_energy(fibers, tr_off, p_off, p_idx, tr_fiber, pos, q, a, kc, out):  # type: ignore[no-untyped-def]
    """out[f] = k sum q_i q_j G_a(r_ij) over the listed pairs of fiber f with other fibers, for f in `fibers`, J.

    Each pair counts in both of its fibers: half the sum over all fibers is the energy of all pairs.
    """
    for n in numba.prange(fibers.shape[0]):
        f = fibers[n]
        e = 0.0
        for i in range(tr_off[f], tr_off[f + 1]):
            for p in range(p_off[i], p_off[i + 1]):
                j = p_idx[p]
                if tr_fiber[j] == f:
                    continue
                big_g, _ = pair_factor(pos[i, 0] - pos[j, 0], pos[i, 1] - pos[j, 1], pos[i, 2] - pos[j, 2], a)
                e += q[i] * q[j] * big_g
        out[f] = kc * e


def tracer_segments(system: Any, tracers: Any) -> tuple[IntArray, FloatArray]:
    """Segment of every tracer: its first node (global, (M,) int64) and fraction t ((M,) float64).

    The same arc-length rule as `hairfield.charged.tracers.tracer_map` (x = (1 - t) x_k + t x_(k+1)).
    """
    fiber = np.asarray(tracers.fiber)
    h = system.segment_length[fiber]
    nseg = (np.diff(system.node_offsets) - 1)[fiber]
    u = np.asarray(tracers.arc_length) / h
    k = np.minimum(np.floor(u).astype(np.int64), nseg - 1)
    return (system.node_offsets[:-1][fiber] + k).astype(np.int64), u - k


@numba.njit(cache=True)
def _greedy_colours(adj_off, adj, order):  # type: ignore[no-untyped-def]
    n = adj_off.shape[0] - 1
    colour = np.full(n, -1, dtype=np.int64)
    mark = np.full(n + 1, -1, dtype=np.int64)
    for v in order:
        for p in range(adj_off[v], adj_off[v + 1]):
            c = colour[adj[p]]
            if c >= 0:
                mark[c] = v
        c = 0
        while mark[c] == v:
            c += 1
        colour[v] = c
    return colour


def pair_distance(pos: FloatArray, pairs: IntArray) -> FloatArray:
    """(P,) distances |pos[i] - pos[j]| of the pairs (P, 2), pos (M, 3), m (compiled: no (P, 3) temporaries)."""
    return cast(FloatArray, _pair_distance(np.ascontiguousarray(pos, dtype=np.float64),
                                           np.ascontiguousarray(pairs, dtype=np.int64)))


@numba.njit(cache=True, parallel=True)
def _pair_distance(pos, pairs):  # type: ignore[no-untyped-def]
    out = np.empty(pairs.shape[0])
    for p in numba.prange(pairs.shape[0]):
        i, j = pairs[p, 0], pairs[p, 1]
        out[p] = np.sqrt((pos[i, 0] - pos[j, 0]) ** 2 + (pos[i, 1] - pos[j, 1]) ** 2 + (pos[i, 2] - pos[j, 2]) ** 2)
    return out


@numba.njit(cache=True)
def _counting_sort(key, n):  # type: ignore[no-untyped-def]
    """(n+1,) offsets and the stable order of `key` (values 0..n-1), in O(len + n)."""
    off = np.zeros(n + 1, dtype=np.int64)
    for k in key:
        off[k + 1] += 1
    for i in range(n):
        off[i + 1] += off[i]
    nxt = off[:-1].copy()
    order = np.empty(key.shape[0], dtype=np.int64)
    for p in range(key.shape[0]):
        order[nxt[key[p]]] = p
        nxt[key[p]] += 1
    return off, order


@numba.njit(cache=True)
def _partners_csr(i, j, n):  # type: ignore[no-untyped-def]
    """`partner_lists` of the pairs (i[p], j[p]): every i's j in pair order, then every j's i.

    The counting sort of `_counting_sort`, written out to scatter the partners directly:
    through `_counting_sort` of the 2P keys and a gather it took 10.0 s for 4.6e7 random
    pairs on 6.4e6 tracers, against 4.9 s (measured).
    """
    off = np.zeros(n + 1, dtype=np.int64)
    for p in range(i.shape[0]):
        off[i[p] + 1] += 1
        off[j[p] + 1] += 1
    for k in range(n):
        off[k + 1] += off[k]
    nxt = off[:-1].copy()
    idx = np.empty(2 * i.shape[0], dtype=np.int64)
    for p in range(i.shape[0]):
        idx[nxt[i[p]]] = j[p]
        nxt[i[p]] += 1
    for p in range(i.shape[0]):
        idx[nxt[j[p]]] = i[p]
        nxt[j[p]] += 1
    return off, idx


@numba.njit(cache=True)
def _partner_fibers(f, t_off, t_order, p_off, p_idx, tracer_fiber, mark, out, k, write):  # type: ignore[no-untyped-def]
    """Fiber f's partner fibers not yet marked with f: marked, written to out[k:] if `write`; the new k."""
    for t in range(t_off[f], t_off[f + 1]):
        i = t_order[t]
        for p in range(p_off[i], p_off[i + 1]):
            g = tracer_fiber[p_idx[p]]
            if g != f and mark[g] != f:
                mark[g] = f
                if write:
                    out[k] = g
                k += 1
    return k


@numba.njit(cache=True)
def _fiber_graph(p_off, p_idx, tracer_fiber, n_fibers):  # type: ignore[no-untyped-def]
    """CSR of every fiber's partner fibers (sorted, each once) from the tracers' partner lists."""
    t_off, t_order = _counting_sort(tracer_fiber, n_fibers)
    mark = np.full(n_fibers, -1, dtype=np.int64)
    deg = np.zeros(n_fibers + 1, dtype=np.int64)
    for f in range(n_fibers):  # first pass: count
        deg[f + 1] = deg[f] + _partner_fibers(f, t_off, t_order, p_off, p_idx, tracer_fiber, mark, deg, 0, False)
    adj = np.empty(deg[n_fibers], dtype=np.int64)
    mark[:] = -1
    for f in range(n_fibers):  # second pass: fill, then sort the fiber's few partners
        _partner_fibers(f, t_off, t_order, p_off, p_idx, tracer_fiber, mark, adj, deg[f], True)
        adj[deg[f]:deg[f + 1]].sort()
    return deg, adj


def fiber_adjacency(pairs: IntArray, tracer_fiber: IntArray, n_fibers: int,
                    partners: tuple[IntArray, IntArray] | None = None) -> tuple[IntArray, IntArray]:
    """CSR of the fiber graph (an edge for every two fibers that share a close pair): (F+1,), (2E,) int64.

    Every fiber's partner fibers are sorted. partners: the pairs' `partner_lists`, if the
    caller has them. Compiled passes over the partner lists rather than numpy's unique
    over one key per pair: on 65,000 fibers (4.6e7 pairs) that sort took 17 s per listing
    (measured, docs/notes/charged-half-scalp.md).
    """
    tracer_fiber = np.ascontiguousarray(tracer_fiber, dtype=np.int64)
    p_off, p_idx = partner_lists(pairs, len(tracer_fiber)) if partners is None else partners
    return cast(tuple[IntArray, IntArray], _fiber_graph(p_off, p_idx, tracer_fiber, int(n_fibers)))


def fiber_colouring(pairs: IntArray, tracer_fiber: IntArray, n_fibers: int,
                    adjacency: tuple[IntArray, IntArray] | None = None) -> IntArray:
    """(F,) colour of every fiber such that no close pair joins two fibers of one colour.

    Greedy colouring of the fiber graph (an edge for every pair of fibers that share a
    close tracer pair), fibers taken by decreasing degree (Welsh-Powell); at most
    max degree + 1 colours.

    Parameters
    ----------
    pairs : (P, 2) int
        Close tracer pairs (global tracer indices).
    tracer_fiber : (M,) int
        Fiber of every tracer.
    n_fibers : int
    adjacency : optional
        The graph's `fiber_adjacency`, if the caller has it.
    """
    adj_off, adj = fiber_adjacency(pairs, tracer_fiber, n_fibers) if adjacency is None else adjacency
    order = np.argsort(-np.diff(adj_off), kind="stable").astype(np.int64)
    return cast(IntArray, _greedy_colours(adj_off, adj, order))


def partner_lists(pairs: IntArray, n_tracers: int) -> tuple[IntArray, IntArray]:
    """CSR of every tracer's close partners, both directions: (M+1,) offsets, (2P,) indices."""
    # a counting sort (compiled) in place of numpy's stable argsort of 2P keys, which took
    # 19 s per listing of 4.6e7 pairs on 65,000 fibers (measured, docs/notes/charged-half-scalp.md); same order
    pairs = np.asarray(pairs, dtype=np.int64)
    return cast(tuple[IntArray, IntArray],
                _partners_csr(np.ascontiguousarray(pairs[:, 0]), np.ascontiguousarray(pairs[:, 1]), int(n_tracers)))


@numba.njit(cache=True, parallel=True)
def _partner_forces(p_off, p_idx, pos, q, a, kc):  # type: ignore[no-untyped-def]
    """(M, 3) force on every tracer from its listed partners p_idx[p_off[i]:p_off[i+1]], N."""
    m = p_off.shape[0] - 1
    out = np.zeros((m, 3))
    for i in numba.prange(m):
        _store_field_sum(out, pos, q, a, kc, i, p_idx, p_off[i], p_off[i + 1], True)
    return out


@dataclass(frozen=True)
class CloseList:
    """Close tracer pairs between different fibers, ready for the sweeps.

    Attributes
    ----------
    pairs : (P, 2) int64
        The pairs (i < j), none inside one fiber.
    p_off, p_idx : (M + 1,), (2P,) int64
        Every tracer's partners (`partner_lists`).
    colour : (F,) int64
        `fiber_colouring` of the fibers.
    adj_off, adj : (F + 1,), (2E,) int64
        Every fiber's partner fibers (`fiber_adjacency`).
    """

    pairs: IntArray
    p_off: IntArray
    p_idx: IntArray
    colour: IntArray
    adj_off: IntArray
    adj: IntArray

    @classmethod
    def build(cls, pairs: IntArray, tracer_fiber: IntArray, n_fibers: int) -> CloseList:
        """From any tracer pairs (those inside one fiber are dropped)."""
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        tracer_fiber = np.asarray(tracer_fiber, dtype=np.int64)
        pairs = pairs[tracer_fiber[pairs[:, 0]] != tracer_fiber[pairs[:, 1]]]
        p_off, p_idx = partner_lists(pairs, len(tracer_fiber))
        adjacency = fiber_adjacency(pairs, tracer_fiber, n_fibers, partners=(p_off, p_idx))
        return cls(pairs, p_off, p_idx, fiber_colouring(pairs, tracer_fiber, n_fibers, adjacency), *adjacency)

    def touched(self, fibers: IntArray) -> IntArray:
        """The fibers `fibers` and their partner fibers, sorted (int64)."""
        fibers = np.asarray(fibers, dtype=np.int64)
        mark = np.zeros(len(self.adj_off) - 1, dtype=bool)
        mark[fibers] = True
        mark[_neighbours(self.adj_off, self.adj, fibers)] = True
        return np.flatnonzero(mark).astype(np.int64)

    @property
    def n_colours(self) -> int:
        """Number of colours."""
        return int(self.colour.max()) + 1 if len(self.colour) else 0

    def tracer_forces(self, pos: FloatArray, charges: FloatArray, regularisation: float) -> FloatArray:
        """(M, 3) force on every tracer from its listed partners, N (the regularised kernel)."""
        from hairfield.constants import K_COULOMB

        return cast(FloatArray, _partner_forces(self.p_off, self.p_idx, np.ascontiguousarray(pos, dtype=np.float64),
                                                np.ascontiguousarray(charges, dtype=np.float64),
                                                float(regularisation), float(K_COULOMB)))


def near_radius_for(pos: FloatArray, limit: float, per_tracer: float, sample: int = 20_000, seed: int = 0,
                    tree: Any = None) -> float:
    """The largest radius <= `limit` with about `per_tracer` close partners per tracer or fewer.

    Estimated on a random sample of the tracers (KD-tree counts), shrinking the radius as
    the cube root of the excess (partners grow as r^3 in a dense tress); m. tree: a
    `scipy.spatial.cKDTree` of pos, if the caller has one.
    """
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    pts = pos if len(pos) <= sample else pos[rng.choice(len(pos), sample, replace=False)]
    tree = cKDTree(pos) if tree is None else tree
    r = float(limit)
    for _ in range(6):
        mean = float(np.mean(tree.query_ball_point(pts, r, return_length=True) - 1))
        if mean <= per_tracer:
            break
        r *= 0.97 * (per_tracer / mean) ** (1.0 / 3.0)
    return r


@dataclass
class SweepResult:
    """Result of `solve_sweeps`.

    Attributes
    ----------
    success : bool
        Every fiber's residual (all partners at their final positions) <= tolerance.
    message : str
    sweeps : int
        Sweeps made.
    colours : int
        Colours of the fiber graph.
    theta, nodes, frames, fiber_residual, energy
        As `hairfield.rod.statics.EquilibriumResult` (energy: the inner energy above, J).
    nit : int
        Most per-fiber iterations in one sweep.
    nfev : int
        Energy evaluations, all fibers.
    positions : (M, 3) float64
        Final tracer positions, m.
    seconds : float
    histories : list of list of float
        The inner energy at the start and after every sweep, J, one list for every
        stretch between far-field updates (`far_update` changes the energy minimised),
        each non-increasing.
    far_updates : int
        Far-field updates made.
    history : list of float
        The last stretch's (property).
    """

    success: bool
    message: str
    sweeps: int
    colours: int
    theta: FloatArray
    nodes: FloatArray
    frames: FloatArray
    fiber_residual: FloatArray
    energy: float
    nit: int
    nfev: int
    positions: FloatArray
    seconds: float
    histories: list[list[float]]
    far_updates: int

    @property
    def history(self) -> list[float]:
        """The energy history of the last stretch between far-field updates, J."""
        return self.histories[-1]


#: `solve_sweeps` solves the fibers still above tolerance together (`_clump`) after this
#: many sweeps when they are at most CLUMP_MAX and CLUMP_SHARE of the fibers
CLUMP_AFTER = 3
CLUMP_MAX = 64
CLUMP_SHARE = 0.05


class Springs(NodeLoad):
    """Proximal springs 1/2 sum_m k_m |x_m - a_m|^2 on the nodes (a separable potential).

    k (N,) N/m, anchors a (N, 3) m: the same term the compiled sweeps add (`solve_sweeps`).
    """

    separable = True

    def __init__(self, stiffness: FloatArray, anchor: FloatArray) -> None:
        self.k = np.asarray(stiffness, dtype=np.float64)
        self.anchor = np.asarray(anchor, dtype=np.float64)

    def __call__(self, nodes: FloatArray) -> tuple[float, FloatArray]:
        """Energy (J) and its gradient with respect to the nodes (N, 3)."""
        d = nodes - self.anchor
        return 0.5 * float(self.k @ np.einsum("ij,ij->i", d, d)), self.k[:, None] * d

    def restrict(self, ns: slice | IntArray) -> Springs:
        """The springs of the nodes ns."""
        return Springs(self.k[ns], self.anchor[ns])


def _clump(system, tracers, fibers, close, theta, nodes, frames, pos, q, a, dead, barrier, t_ref, tolerance,  # type: ignore[no-untyped-def]
           max_iterations, spring=None):
    """Minimise `fibers` as one problem (L-BFGS), everything else held; updates the arrays in place.

    Their mutual close pairs and every pair inside each of them are exact and move; their
    pairs with other fibers see those at their positions `pos`.
    """
    from hairfield.charged.nearfield import GroupNear
    from hairfield.rod.statics import solve_subset

    part = system.subset(fibers)
    js, ns = part.joints, part.nodes
    sub_map, tr = tracers.subset(fibers, ns)
    loc = np.full(len(q), -1, dtype=np.int64)
    loc[tr] = np.arange(len(tr))
    i, j = close.pairs[:, 0], close.pairs[:, 1]
    in_i, in_j = loc[i] >= 0, loc[j] >= 0
    mutual = np.stack([loc[i[in_i & in_j]], loc[j[in_i & in_j]]], axis=1)
    own = []
    for f in range(len(fibers)):
        idx = np.arange(sub_map.offsets[f], sub_map.offsets[f + 1])
        u, v = np.triu_indices(len(idx), 1)
        own.append(np.stack([idx[u], idx[v]], axis=1))
    intra = np.concatenate([mutual, *own]).astype(np.int64)
    out_i = np.concatenate([i[in_i & ~in_j], j[in_j & ~in_i]])  # clump side
    out_j = np.concatenate([j[in_i & ~in_j], i[in_j & ~in_i]])  # fixed side
    near = GroupNear(sub_map, intra, q[tr], a, loc[out_i], pos[out_j], q[out_j])
    held = [p for p in (barrier, spring) if p is not None]  # restricted to the clump's nodes
    r = solve_subset(part, theta0=theta[js], external_forces=dead[ns], potentials=held, own_potentials=[near],
                     tolerance=tolerance, max_iterations=max_iterations, t_ref=t_ref[fibers])
    theta[js], nodes[ns], frames[js] = r.theta, r.nodes, r.frames
    pos[tr] = sub_map.positions(r.nodes)
    log.debug("clump of %d fibers: %d mutual and %d outside pairs, %s", len(fibers), len(mutual), len(out_i),
              r.message)


def solve_sweeps(
    system: Any,
    tracers: Any,
    theta0: FloatArray,
    pairs: IntArray | CloseList,
    *,
    dead_loads: FloatArray,
    barrier: Any,
    regularisation: float,
    t_ref: FloatArray,
    tolerance: float,
    max_iterations: int,
    max_sweeps: int = 8,
    charges: FloatArray | None = None,
    workers: int | None = None,
    spring: Springs | None = None,
    far_update: Callable[[FloatArray], FloatArray] | None = None,
    max_far_updates: int | None = None,
) -> SweepResult:
    """Minimise rods + dead loads + head barrier + exact close-pair Coulomb energy by coloured sweeps.

    Parameters
    ----------
    system : RodSystem
    tracers : hairfield.charged.tracers.TracerMap
    theta0 : (J, 3) float64
        Start (joint rotations).
    pairs : (P, 2) int or CloseList
        Close tracer pairs between fibers whose energy is exact (each pair once; pairs
        inside one fiber are dropped, every pair inside a fiber is exact).
    dead_loads : (N, 3) float64
        Dead loads at the nodes besides gravity (the frozen far field, without the
        listed pairs and without each fiber's own field: `self_forces`), N.
    barrier : hairfield.loads.barrier.HeadBarrier or None
        The head barrier (compiled through `HeadBarrier.grid_kernel`).
    regularisation : float
        Radius a of the pair kernel, m.
    t_ref : (F,) float64
        Torque reference of every fiber's residual, N m.
    tolerance : float
        Relative torque residual every fiber must reach.
    max_iterations : int
        L-BFGS iterations per fiber and sweep.
    max_sweeps : int
        Sweeps at most.
    charges : (M,) float64, optional
        Tracer charges, C (default the map's; a charging step passes its fraction of them).
    workers : int, optional
        Threads (default numba's thread count).
    spring : Springs, optional
        Proximal springs on all N nodes, added to the energy minimised (compiled here, as
        the potential itself in the clump finish).
    far_update : callable, optional
        far_update(pos) -> (N, 3) node forces added to `dead_loads` after every sweep but
        the last, from the tracer positions (M, 3) then (the split coupling's
        particle-mesh correction of its frozen far field, `hairfield.charged`). Every
        fiber is then measured again with its new loads.
    max_far_updates : int, optional
        At most this many far-field updates (default: after every sweep but the last).
    """
    from hairfield.constants import K_COULOMB
    from hairfield.rod.statics import NO_SPRINGS, barrier_args, lbfgs_fibers, run_packets

    t_start = time.perf_counter()
    nf = system.n_fibers
    tr_node, tr_t = tracer_segments(system, tracers)
    tr_fiber = np.asarray(tracers.fiber, dtype=np.int64)
    close = pairs if isinstance(pairs, CloseList) else CloseList.build(pairs, tr_fiber, nf)
    p_off, p_idx, colour, n_col = close.p_off, close.p_idx, close.colour, close.n_colours
    theta = np.array(theta0, dtype=np.float64, order="C")
    nodes, frames = system.positions(theta)
    nodes = np.ascontiguousarray(nodes)
    frames = np.ascontiguousarray(frames)
    pos = np.ascontiguousarray(tracers.positions(nodes))
    q = np.ascontiguousarray(tracers.charges if charges is None else charges, dtype=np.float64)
    near = (True, np.asarray(tracers.offsets, dtype=np.int64), tr_node, np.ascontiguousarray(tr_t), q, p_off, p_idx,
            tr_fiber, pos, float(regularisation), float(K_COULOMB), True)
    energy = np.zeros(nf)
    fres = np.full(nf, np.inf)
    nit = np.zeros(nf, dtype=np.int64)
    nfev = np.zeros(nf, dtype=np.int64)
    status = np.zeros(nf, dtype=np.int64)
    bar = barrier_args(None if barrier is None else barrier.grid_kernel())
    springs = NO_SPRINGS if spring is None else (np.ascontiguousarray(spring.k), np.ascontiguousarray(spring.anchor))
    dead0 = np.ascontiguousarray(dead_loads, dtype=np.float64)
    loads = (system.node_mass, system.gravity, dead0.copy() if far_update is not None else dead0, True, *springs)
    t_ref = np.ascontiguousarray(t_ref, dtype=np.float64)

    def run(fibers: IntArray, max_iter: int) -> None:
        args = (system.joint_offsets, system.segment_length, system.root_position, system.root_frame,
                system.stiffness, system.rest_theta, loads, bar, near, t_ref, float(tolerance), int(max_iter),
                theta, nodes, frames, energy, fres, nit, nfev, status)
        run_packets(lbfgs_fibers, fibers, args, workers)  # type: ignore[no-untyped-call]

    by_colour = [np.flatnonzero(colour == c).astype(np.int64) for c in range(n_col)]
    a, kc = float(regularisation), float(K_COULOMB)

    tr_off = np.asarray(tracers.offsets, dtype=np.int64)
    cross = np.zeros(nf)  # every fiber's energy with its partners (each pair in both fibers)

    def refresh(fibers: IntArray) -> None:
        """Energies and residuals of `fibers` with all partners where they now are (no iteration)."""
        run(fibers, 0)
        _fiber_cross_energy(fibers, tr_off, p_off, p_idx, tr_fiber, pos, q, a, kc, cross)

    def total_energy() -> float:
        # every fiber's energy counts its pairs with other fibers in full: take one copy out
        return float(energy.sum()) - 0.5 * float(cross.sum())

    every = np.arange(nf, dtype=np.int64)
    refresh(every)
    history = [total_energy()]
    histories = [history]
    updates = 0
    most = 0
    evals = 0
    sweeps = 0
    todo = np.ones(nf, dtype=bool)
    for sweeps in range(1, max_sweeps + 1):
        worst = 0
        solved = np.flatnonzero(todo).astype(np.int64)
        for fibs in by_colour:
            fibs = fibs[todo[fibs]]
            if fibs.size:
                run(fibs, max_iterations)
                worst = max(worst, int(nit[fibs].max()))
                evals += int(nfev[fibs].sum())
        most = max(most, worst)
        # the residuals with all partners where they now are (no iteration): only the
        # fibers solved and their partners can have changed. Why not all: on 65,000 fibers
        # (4.6e7 pairs) the pass over all of them took most of a late sweep's time, when
        # a few hundred fibers were left to solve (measured, docs/notes/charged-half-scalp.md)
        refresh(close.touched(solved))
        history.append(total_energy())
        if far_update is not None and sweeps < max_sweeps and (max_far_updates is None or updates < max_far_updates):
            # new loads for all fibers: a new energy (and history); the pair energies stay
            loads[2][:] = dead0 + far_update(pos)
            run(every, 0)
            updates += 1
            history = [total_energy()]
            histories.append(history)
        todo = fres > tolerance
        log.debug("sweep %d: %d colours, %d iterations at most, %d fibers above %.1e (largest %.2e)", sweeps, n_col,
                  worst, int(todo.sum()), tolerance, float(fres.max()))
        if not todo.any():
            break
        if sweeps >= CLUMP_AFTER and todo.sum() <= min(CLUMP_MAX, max(2, CLUMP_SHARE * nf)):
            # the few fibers left are coupled to each other too strongly for fiber-by-fiber
            # sweeps (two fibers hanging side by side along their length): solve them together
            clumped = np.flatnonzero(todo).astype(np.int64)
            _clump(system, tracers, clumped, close, theta, nodes, frames, pos, q, a, loads[2],  # type: ignore[no-untyped-call]
                   barrier, t_ref, tolerance, max_iterations, spring)
            refresh(close.touched(clumped))
            history.append(total_energy())
            todo = fres > tolerance
            log.debug("sweep %d: clump finish, %d fibers above %.1e (largest %.2e)", sweeps, int(todo.sum()),
                      tolerance, float(fres.max()))
            if not todo.any():
                break
    ok = not todo.any()
    residual = float(fres.max()) if nf else 0.0
    msg = (f"converged: {sweeps} sweeps" if ok else
           f"not converged: {int(todo.sum())} fibers above {tolerance:.1e} after {sweeps} sweeps "
           f"(largest {residual:.2e})")
    return SweepResult(ok, msg, sweeps, n_col, theta, nodes, frames, fres.copy(), history[-1], most, evals, pos,
                       time.perf_counter() - t_start, histories, updates)
