"""The numerical kernels of the set code, on arrays (A, b) of {x : A x <= b}: redundancy removal,
Fourier-Motzkin elimination and the small LPs. :mod:`.polytope` wraps them in the set type.

The tolerance policy is the one in :mod:`.base`. Redundancy removal is geometric
(sets-notes.md): from a strictly interior point, ``scipy.spatial.HalfspaceIntersection`` keeps the
rows that are facets (the vertices of the dual hull); it also tells whether the set is bounded and
gives the vertices, which :func:`qhull_reduce` hands back with the interior point (a
:class:`Reduced`), so that the polytope built from them needs no further LP or qhull call. Where
qhull fails the fallbacks are, in order: qhull with ``Q14`` (merge pinched vertices, for
"dupridge" / QH6271 "wide merge" errors), qhull with joggled input ``QJ`` whose kept rows are then
verified against every row at the vertices, qhull on ``QHULL_CHUNK`` new rows at a time with the
facets found so far (a row redundant among some rows is redundant in the whole set), and last an
LP per row (:func:`lp_reduce`), bounded by ``WorkLimits.max_lp_rows`` with the clock checked
before every LP: never an unbounded fallback. A qhull call, which no clock can interrupt, is
refused before it starts when its forecast (the rate seen in the same computation, times its
rows^QHULL_EXPONENT) would end past ``WorkLimits.max_seconds``.

Fourier-Motzkin can combine only the pairs of facets that meet in a ridge (:func:`adjacent_pairs`,
from an incidence of rows with vertices, :func:`incidence`): the others give redundant rows
(issue 19: 1,042 of 284,089 pairs in one step, the same set). :func:`max_min_scalar` is the exact
scalar max-min that checks such a step and the certificate of a one-input RCI set.
"""

from __future__ import annotations

import time
import weakref
from typing import NamedTuple

import numpy as np
from scipy import sparse
from scipy.optimize import linprog
from scipy.spatial import HalfspaceIntersection, QhullError

from .base import ABS_TOL, EMPTY_TOL, NO_LIMITS, RADIUS_CAP, ZERO_TOL, LimitExceeded, PolytopeError, WorkLimits

__all__ = ["Reduced", "fourier_motzkin", "fm_rows", "incidence", "adjacent_pairs", "max_min_scalar", "prefilter",
           "chebyshev", "lp_max", "qhull_reduce", "lp_reduce", "interval_reduce", "dedupe", "sorted_groups",
           "QHULL_CHUNK", "QHULL_MAX_DIM", "QHULL_EXPONENT", "TIGHT_TOL"]

#: rows per qhull call when a large row set is reduced in chunks (the third fallback).
QHULL_CHUNK = 20_000
#: qhull is not run above this dimension: its halfspace intersection enumerates the vertices,
#: and a set as simple as K (boxes on outputs, inputs and Delta u) has up to 2^n of them (issue 19:
#: K of a 14-state plant with 2 inputs, 18 dimensions, took 45 s and 1.1 GB in qhull). Above it the
#: reduction is one LP per row (:func:`lp_reduce`), polynomial in the size.
QHULL_MAX_DIM = 8
#: qhull's time is forecast as rate x rows^QHULL_EXPONENT (:func:`_qhull_clock`); measured on the
#: RCI iterations in R^5 and R^6: 0.07 s at 1,400 rows to 1.2 s at 7,200 (an exponent of 1.3-1.7)
QHULL_EXPONENT = 1.5
#: only calls of at least this many rows and seconds set the rate (below, the fixed cost dominates)
QHULL_RATE_MIN_ROWS, QHULL_RATE_MIN_S = 500, 0.005
#: a retry after a failed qhull run is forecast at this many times the rate seen (the fallbacks
#: are slower: Q14 took 1.5 s and 12 s after default runs that failed in 1.4 s and 0.34 s)
QHULL_FALLBACK_FACTOR = 2.0
#: the qhull rates seen, per computation (its WorkLimits) and dimension
_QHULL_RATES: "weakref.WeakKeyDictionary[WorkLimits, dict[int, float]]" = weakref.WeakKeyDictionary()
#: a vertex is on a row (for the adjacency test of :func:`adjacent_pairs`) when its slack is at most
#: this, relative to the size of the set: generous, since a vertex counted on a row it misses can
#: only keep a pair that the reduction then drops, while one missed could lose a facet
TIGHT_TOL = 1e-7


class Reduced(NamedTuple):
    """A minimal H-representation from qhull: the facet rows, the vertices (none if unbounded),
    whether the set is bounded, and a strictly interior point."""

    A: np.ndarray
    b: np.ndarray
    V: np.ndarray
    bounded: bool
    point: np.ndarray


def fm_rows(A: np.ndarray, j: int) -> int:
    """Rows that eliminating variable j from A x <= b by Fourier-Motzkin builds: the rows with
    a_j = 0 plus positives x negatives."""
    a = A[:, j]
    n_pos, n_neg = int(np.sum(a > ZERO_TOL)), int(np.sum(a < -ZERO_TOL))
    return A.shape[0] - n_pos - n_neg + n_pos * n_neg


def fourier_motzkin(A: np.ndarray, b: np.ndarray, j: int, limits: WorkLimits = NO_LIMITS,
                    pairs: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Eliminate variable j from A x <= b: rows with a_j = 0 stay, each (positive, negative) pair
    is combined so that x_j cancels. Returns the rows over the remaining variables.

    ``pairs`` (row indices (p, q) into A, from :func:`adjacent_pairs`): combine only these pairs,
    in the order of the full elimination, with the same arithmetic.

    The row count (zeros + pairs) is checked against ``limits.max_rows`` and the array size
    against ``limits.max_bytes`` before anything is built."""
    a = A[:, j]
    pos, neg = a > ZERO_TOL, a < -ZERO_TOL
    zer = ~(pos | neg)
    n_pos, n_neg, n_zer = int(pos.sum()), int(neg.sum()), int(zer.sum())
    if pairs is None:
        rows = n_zer + n_pos * n_neg
        what = f"Fourier-Motzkin elimination ({n_pos} x {n_neg} row pairs + {n_zer} rows in R^{A.shape[1]})"
    else:
        rows = n_zer + pairs[0].size
        what = (f"Fourier-Motzkin elimination ({pairs[0].size:,} adjacent of {n_pos} x {n_neg} row pairs + "
                f"{n_zer} rows in R^{A.shape[1]})")
    limits.check_rows(rows, what)
    limits.check_bytes(rows * A.shape[1] * 8, what)
    rest = np.delete(A, j, axis=1)
    if pairs is not None:
        p, q = pairs
        comb_A = rest[p] / a[p, None] + rest[q] / -a[q, None]
        comb_b = b[p] / a[p] + b[q] / -a[q]
        return np.vstack([rest[zer], comb_A]), np.concatenate([b[zer], comb_b])
    Ap, bp = rest[pos] / a[pos, None], b[pos] / a[pos]
    An, bn = rest[neg] / -a[neg, None], b[neg] / -a[neg]
    comb_A = (Ap[:, None, :] + An[None, :, :]).reshape(-1, rest.shape[1])
    comb_b = (bp[:, None] + bn[None, :]).ravel()
    return np.vstack([rest[zer], comb_A]), np.concatenate([b[zer], comb_b])


def incidence(A: np.ndarray, b: np.ndarray, V: np.ndarray, limits: WorkLimits = NO_LIMITS) -> sparse.csr_matrix:
    """Which rows of {A x <= b} hold with equality at which of the points V (slack at most
    ``TIGHT_TOL`` relative to the size of V): a sparse (rows x points) 0/1 matrix, built in chunks."""
    tol = TIGHT_TOL * max(1.0, float(np.max(np.abs(V)))) if V.size else 0.0
    ii, vv = [np.zeros(0, int)], [np.zeros(0, int)]
    step = limits.chunk(8 * max(1, A.shape[0]))
    for s0 in range(0, V.shape[0], step):
        limits.check_time(f"incidence of {A.shape[0]} rows at {V.shape[0]} vertices")
        r, v = np.nonzero(b[:, None] - A @ V[s0:s0 + step].T <= tol)
        ii.append(r)
        vv.append(v + s0)
    ii, vv = np.concatenate(ii), np.concatenate(vv)
    return sparse.csr_matrix((np.ones(ii.size, np.int32), (ii, vv)), shape=(A.shape[0], V.shape[0]))


def adjacent_pairs(A: np.ndarray, j: int, T: sparse.csr_matrix, need: int,
                   free: np.ndarray | None = None, limits: WorkLimits = NO_LIMITS) -> tuple[np.ndarray, np.ndarray]:
    """The (positive, negative) row pairs in variable j worth combining by Fourier-Motzkin.

    The combination of two rows can be a facet of the projection only if the two are facets
    meeting in a ridge (a face of dimension d - 2 of the polytope in R^d; the adjacency condition
    of Fourier-Motzkin elimination). ``T`` is an incidence of A's rows with points, chosen by the
    caller so that adjacent rows have at least ``need`` points in common (the polytope's vertices
    and need = d - 1, a ridge's worth; or a set whose face lattice the rows inherit). Rows marked
    in ``free`` have no incidence and pair with every row of the opposite sign. Returns row
    indices (p, q) into A, in the order of the full elimination (by p, then q)."""
    a = A[:, j]
    is_pos, is_neg = a > ZERO_TOL, a < -ZERO_TOL
    fr = np.zeros(A.shape[0], bool) if free is None else np.asarray(free, bool)
    pos_t, neg_t = np.flatnonzero(is_pos & ~fr), np.flatnonzero(is_neg & ~fr)
    ps, qs = [], []
    if pos_t.size and neg_t.size:
        limits.check_time(f"adjacency of {pos_t.size} x {neg_t.size} row pairs")
        common = (T[pos_t] @ T[neg_t].T).tocoo()
        keep = common.data >= need
        ps.append(pos_t[common.row[keep]])
        qs.append(neg_t[common.col[keep]])
    pos_f, neg_f = np.flatnonzero(is_pos & fr), np.flatnonzero(is_neg & fr)
    neg_all = np.flatnonzero(is_neg)
    ps += [np.repeat(pos_f, neg_all.size), np.repeat(pos_t, neg_f.size)]
    qs += [np.tile(neg_all, pos_f.size), np.tile(neg_f, pos_t.size)]
    p, q = np.concatenate(ps).astype(int), np.concatenate(qs).astype(int)
    order = np.lexsort((q, p))
    return p[order], q[order]


def max_min_scalar(beta: np.ndarray, alpha: np.ndarray, max_steps: int = 200, target: float | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """t_v = max_d min_r (beta_vr - alpha_r d) for each row v of beta (scalar d), and the witness d_v.
    With ``target``, a row stops as soon as it is decided: its witness reaches the target, or its
    upper bound falls below it (then t_v is only a lower bound, on the right side of the target).

    The function is concave: lines with alpha > 0 decrease, alpha < 0 increase, alpha = 0 are
    constant. A bracket [lo, hi] has an increasing active line at lo and a decreasing one at hi;
    their intersection gives an upper bound (that pair's height) and a new point whose value is a
    lower bound; the active line there moves one end. Stops when the bounds meet (to 1e-13,
    relative); a bisection step every fourth step bounds the number of steps."""
    pos, neg = alpha > 1e-14, alpha < -1e-14
    zer = ~(pos | neg)
    const = beta[:, zer].min(axis=1) if np.any(zer) else np.full(beta.shape[0], np.inf)
    if not (np.any(pos) and np.any(neg)):
        return const, np.zeros(beta.shape[0])  # unreachable with a Delta U box in K
    Bp, ap, Bn, an = beta[:, pos], alpha[pos], beta[:, neg], alpha[neg]
    rows = np.arange(beta.shape[0])

    def value(d, idx):
        vp = Bp[idx] - ap[None, :] * d[:, None]
        vn = Bn[idx] - an[None, :] * d[:, None]
        ip, iN = vp.argmin(axis=1), vn.argmin(axis=1)
        jj = np.arange(idx.size)
        return vp[jj, ip], ip, vn[jj, iN], iN

    # zero crossings bracket the maximiser: at lo every increasing line is <= 0 <= every decreasing one
    cross_p, cross_n = Bp / ap, Bn / an
    lo = np.minimum(cross_p.min(axis=1), cross_n.min(axis=1))
    hi = np.maximum(cross_p.max(axis=1), cross_n.max(axis=1))
    vp, _, vn, n_lo = value(lo, rows)
    best, arg = np.minimum(vp, vn), lo.copy()
    vp, p_hi, vn, _ = value(hi, rows)
    better = np.minimum(vp, vn) > best
    best[better], arg[better] = np.minimum(vp, vn)[better], hi[better]
    upper = np.full(beta.shape[0], np.inf)
    act = rows
    for k in range(max_steps):
        p, q = p_hi[act], n_lo[act]
        bp, app, bn, anq = Bp[act, p], ap[p], Bn[act, q], an[q]
        upper[act] = np.minimum(upper[act], (bp * -anq + bn * app) / (app - anq))  # the pair's height
        d = (bp - bn) / (app - anq) if k % 4 != 3 else 0.5 * (lo[act] + hi[act])
        d = np.clip(d, lo[act], hi[act])
        vp, ip, vn, iN = value(d, act)
        val = np.minimum(vp, vn)
        better = val > best[act]
        best[act[better]], arg[act[better]] = val[better], d[better]
        up = vn < vp                                       # an increasing line is active: go right
        lo[act[up]], n_lo[act[up]] = d[up], iN[up]
        hi[act[~up]], p_hi[act[~up]] = d[~up], ip[~up]
        open_ = upper[act] - best[act] > 1e-13 * np.maximum(1.0, np.abs(upper[act]))
        if target is not None:
            open_ &= (best[act] < target) & (upper[act] >= target)
        act = act[open_]
        if act.size == 0:
            break
    return np.minimum(best, const), arg


def prefilter(A, b, k, lo, hi, V, limits: WorkLimits):
    """Drop rows that cannot be facets of a set inside the outer set (box [lo, hi], and the hull of
    V times the box of coordinates k.. when V is given): b_i > h_outer(a_i) + ABS_TOL."""
    c, h = (lo + hi) / 2, (hi - lo) / 2
    keep = b <= A @ c + np.abs(A) @ h + ABS_TOL
    if V is not None and V.shape[0] and np.any(keep):
        idx = np.flatnonzero(keep)
        step = limits.chunk(8 * (V.shape[0] + A.shape[1]))
        for s0 in range(0, idx.size, step):
            limits.check_time(f"pre-filter of {idx.size} rows at {V.shape[0]} vertices")
            rows = idx[s0:s0 + step]
            Ar = A[rows]
            hv = np.max(Ar[:, :k] @ V.T, axis=1) + Ar[:, k:] @ c[k:] + np.abs(Ar[:, k:]) @ h[k:]
            keep[rows] = b[rows] <= hv + ABS_TOL
    return A[keep], b[keep]


def chebyshev(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    """Chebyshev centre by LP (rows assumed unit norm): max r s.t. A c + r <= b."""
    n = A.shape[1]
    if A.shape[0] == 0:
        return np.zeros(n), np.inf
    # HiGHS' default chooses the method itself; on a numerically hard, near-degenerate LP it can
    # end with an unknown status, so the simplex and interior-point variants are tried in turn.
    for method in ("highs", "highs-ds", "highs-ipm"):
        res = linprog(
            np.r_[np.zeros(n), -1.0],
            A_ub=np.hstack([A, np.ones((A.shape[0], 1))]),
            b_ub=b,
            bounds=[(None, None)] * n + [(None, RADIUS_CAP)],
            method=method,
        )
        if res.status == 2:
            return np.zeros(n), -np.inf
        if res.status == 0:
            return res.x[:n], float(res.x[n])
    raise PolytopeError(f"Chebyshev LP failed: {res.message}")


def lp_max(A: np.ndarray, b: np.ndarray, d: np.ndarray) -> float:
    res = linprog(-d, A_ub=A, b_ub=b, bounds=[(None, None)] * A.shape[1], method="highs")
    if res.status == 3:
        return np.inf
    if res.status == 2:
        return -np.inf
    if res.status != 0:
        raise PolytopeError(f"support LP failed: {res.message}")
    return float(-res.fun)


def _qhull_clock(limits: WorkLimits, d: int, rows: int, fallback: bool, what: str) -> None:
    """Refuse a qhull call that is forecast to end after ``limits.max_seconds``: one qhull call
    cannot be interrupted. The forecast is the largest rate seen in this computation (this
    ``limits``) and dimension, seconds per rows^QHULL_EXPONENT, times the rows; times
    ``QHULL_FALLBACK_FACTOR`` for a retry after a failed run (a failed run is timed as well).
    No forecast before the first call of a dimension that sets a rate, nor without a time limit."""
    if limits.max_seconds is None:
        return
    rate = _QHULL_RATES.get(limits, {}).get(d)
    if rate is None:
        return
    forecast = rate * rows ** QHULL_EXPONENT * (QHULL_FALLBACK_FACTOR if fallback else 1.0)
    elapsed = time.perf_counter() - limits.start
    if elapsed + forecast > limits.max_seconds:
        raise LimitExceeded("max_seconds", elapsed + forecast, limits.max_seconds,
                            f"{what} (forecast {forecast:.2g} s: one qhull call cannot be interrupted)")


def _qhull_timed(A: np.ndarray, b: np.ndarray, c: np.ndarray, options: str | None, limits: WorkLimits,
                 fallback: bool = False):
    """:func:`_qhull_facets` within the time limit: forecast and refused before (:func:`_qhull_clock`),
    timed after (failed runs too)."""
    d, rows = A.shape[1], A.shape[0]
    _qhull_clock(limits, d, rows, fallback, f"qhull{' ' + options if options else ''} on {rows} rows in R^{d}")
    t = time.perf_counter()
    try:
        return _qhull_facets(A, b, c, options)
    finally:
        dt = time.perf_counter() - t
        if limits.max_seconds is not None and rows >= QHULL_RATE_MIN_ROWS and dt >= QHULL_RATE_MIN_S:
            rates = _QHULL_RATES.setdefault(limits, {})
            rates[d] = max(rates.get(d, 0.0), dt / rows ** QHULL_EXPONENT)


def _qhull_facets(A: np.ndarray, b: np.ndarray, c: np.ndarray, options: str | None):
    """(kept row indices, vertices, bounded) from one qhull run; raises QhullError / ValueError."""
    with np.errstate(divide="ignore", invalid="ignore"):  # unbounded: points at infinity, unused
        hs = HalfspaceIntersection(np.hstack([A, -b[:, None]]), c, qhull_options=options)
    keep = np.unique(np.concatenate([np.asarray(f) for f in hs.dual_facets]))
    bounded = bool(np.all(hs.dual_equations[:, -1] < 0))
    return keep, (_canonical(hs.intersections) if bounded else np.zeros((0, A.shape[1]))), bounded


def _canonical(V: np.ndarray) -> np.ndarray:
    """Vertices without qhull's repeats (a degenerate vertex comes once per simplicial facet) and in
    lexicographic order, so that a set's vertices do not depend on how it was computed."""
    if V.shape[0] <= 1:
        return V
    s = max(1.0, float(np.max(np.abs(V))))
    order, new = sorted_groups(np.round(V / s, 10))
    return V[order[new]]


def _violated(A: np.ndarray, b: np.ndarray, V: np.ndarray, limits: WorkLimits) -> np.ndarray:
    """Indices of rows that some vertex violates by more than ABS_TOL (box pre-test, in chunks)."""
    lo, hi = V.min(axis=0), V.max(axis=0)
    c, h = (lo + hi) / 2, (hi - lo) / 2
    cand = np.flatnonzero(A @ c + np.abs(A) @ h > b + ABS_TOL)
    out = [np.zeros(0, int)]
    step = limits.chunk(8 * V.shape[0])
    for s0 in range(0, cand.size, step):
        rows = cand[s0:s0 + step]
        out.append(rows[np.max(A[rows] @ V.T, axis=1) > b[rows] + ABS_TOL])
    return np.concatenate(out)


def _facets_plain(A, b, c, limits: WorkLimits):
    """qhull with its default options, then with Q14 (merge pinched vertices); None if both fail."""
    for opts in (None, ("Qx Q14" if A.shape[1] > 4 else "Q14")):
        try:
            return _qhull_timed(A, b, c, opts, limits, fallback=opts is not None)
        except LimitExceeded:
            raise
        except (QhullError, ValueError):
            limits.check_time(f"qhull on {A.shape[0]} rows in R^{A.shape[1]}")
    return None


def _facets_joggled(A, b, c, limits: WorkLimits):
    """qhull on joggled input (QJ), verified: the kept rows describe the whole set iff their
    vertices satisfy every row; violated rows are added back (three rounds at most)."""
    try:
        keep, _, bounded = _qhull_timed(A, b, c, "QJ", limits, fallback=True)
    except LimitExceeded:
        raise
    except (QhullError, ValueError):
        return None
    if not bounded:
        return None  # nothing to verify against
    for _ in range(3):
        limits.check_time(f"verifying a joggled qhull reduction of {A.shape[0]} rows in R^{A.shape[1]}")
        res = _facets_plain(A[keep], b[keep], c, limits)
        if res is None or not res[2]:
            return None
        sub, V, bounded = res
        keep = keep[sub]
        bad = _violated(A, b, V, limits)
        if bad.size == 0:
            return keep, V, bounded
        keep = np.union1d(keep, bad)
    return None


def _facets_chunked(A, b, c, limits: WorkLimits):
    """Reduce incrementally, QHULL_CHUNK new rows at a time together with the facets found so far
    (a row redundant among a subset of the rows is redundant in the whole set)."""
    keep, res = np.zeros(0, int), None
    for s0 in range(0, A.shape[0], QHULL_CHUNK):
        limits.check_time(f"qhull on chunks of {QHULL_CHUNK} of {A.shape[0]} rows in R^{A.shape[1]}")
        cand = np.concatenate([keep, np.arange(s0, min(s0 + QHULL_CHUNK, A.shape[0]))])
        res = _facets_plain(A[cand], b[cand], c, limits)
        keep = cand if res is None else cand[res[0]]   # unreduced rows are carried to the next step
    if res is None:
        return None
    return keep, res[1], res[2]


def qhull_reduce(A: np.ndarray, b: np.ndarray, cheb, limits: WorkLimits = NO_LIMITS) -> Reduced | None:
    """Facet rows, vertices and boundedness from qhull's halfspace intersection, with the fallbacks
    of the module docstring (all but the LP), from the strictly interior point of ``cheb`` =
    (point, slack). None where qhull cannot run."""
    c, r = cheb
    n = A.shape[1]
    if n > QHULL_MAX_DIM:
        return None
    if r <= EMPTY_TOL or n < 2 or A.shape[0] <= n:
        if n == 1 and r > EMPTY_TOL:
            return interval_reduce(A, b)
        return None
    c = np.asarray(c, float)
    # qhull holds the dual points and its facets: a few times the input
    limits.check_bytes(A.shape[0] * (n + 1) * 8 * 4, f"qhull on {A.shape[0]} rows in R^{n}")
    res = _facets_plain(A, b, c, limits) or _facets_joggled(A, b, c, limits)
    if res is None and A.shape[0] > QHULL_CHUNK:
        res = _facets_chunked(A, b, c, limits)
    if res is None:
        return None
    keep, V, bounded = res
    return Reduced(A[keep].copy(), b[keep].copy(), V, bounded, c)


def interval_reduce(A: np.ndarray, b: np.ndarray) -> Reduced:
    """The one-dimensional case: at most two rows, the end points as vertices (kept, as qhull's)."""
    a = A[:, 0]
    hi = np.min(b[a > 0] / a[a > 0]) if np.any(a > 0) else np.inf
    lw = np.max(b[a < 0] / a[a < 0]) if np.any(a < 0) else -np.inf
    rows, bs = [], []
    if np.isfinite(hi):
        rows.append(1.0), bs.append(hi)
    if np.isfinite(lw):
        rows.append(-1.0), bs.append(-lw)
    bounded = bool(np.isfinite(hi) and np.isfinite(lw))
    V = np.array([[lw], [hi]]) if bounded else np.zeros((0, 1))
    inner = np.array([(lw + hi) / 2 if bounded else (hi - 1.0 if np.isfinite(hi) else lw + 1.0)])
    return Reduced(np.array(rows).reshape(-1, 1), np.array(bs, float), V, bounded, inner)


def lp_reduce(A: np.ndarray, b: np.ndarray, limits: WorkLimits = NO_LIMITS) -> tuple[np.ndarray, np.ndarray]:
    """Last fallback: row i is redundant if max a_i'x over the other rows (and b_i + 1) is <= b_i.

    Bounded: rows outside the bounding box (2 n LPs) are dropped first, at most
    ``limits.max_lp_rows`` rows are taken, and the clock is checked before every LP."""
    n = A.shape[1]
    what = (f"LP-per-row redundancy removal of {A.shape[0]} rows in R^{n} "
            f"({'above QHULL_MAX_DIM' if n > QHULL_MAX_DIM else 'qhull failed'})")
    if A.shape[0] > 4 * n:
        limits.check_time(what)
        hi = np.array([lp_max(A, b, e) for e in np.eye(n)])
        lo = -np.array([lp_max(A, b, -e) for e in np.eye(n)])
        if np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)):
            c, h = (lo + hi) / 2, (hi - lo) / 2
            inside = b <= A @ c + np.abs(A) @ h + ABS_TOL
            A, b = A[inside], b[inside]
    if A.shape[0] > limits.max_lp_rows:
        raise LimitExceeded("max_lp_rows", A.shape[0], limits.max_lp_rows, what)
    keep = np.ones(A.shape[0], bool)
    for i in range(A.shape[0]):
        limits.check_time(what)
        keep[i] = False
        idx = np.flatnonzero(keep)
        Ai = np.vstack([A[idx], A[i]])
        bi = np.concatenate([b[idx], [b[i] + 1.0]])
        if lp_max(Ai, bi, A[i]) > b[i] + ABS_TOL:
            keep[i] = True
    return A[keep].copy(), b[keep].copy()


def dedupe(A: np.ndarray, b: np.ndarray, where: bool = False):
    """Merge rows whose normalised normals agree within DUP_TOL, keeping the smallest b (rows come
    out in lexicographic order of their rounded normals). ``where``: also return, for every input
    row, the index of the output row it was merged into."""
    if A.shape[0] <= 1:
        return (A.copy(), b.copy(), np.arange(A.shape[0])) if where else (A.copy(), b.copy())
    order, new = sorted_groups(np.round(A, 10))  # DUP_TOL = 1e-10
    group = np.cumsum(new) - 1
    nb = np.full(group[-1] + 1, np.inf)
    np.minimum.at(nb, group, b[order])
    if not where:
        return A[order[new]], nb
    out = np.empty(A.shape[0], int)
    out[order] = group
    return A[order[new]], nb, out


def sorted_groups(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Stable lexicographic order of the rows of ``key`` and a mask of the first row of each group
    of equal rows (in that order): np.unique(axis=0) without its overhead on small arrays."""
    order = np.lexsort(key.T[::-1])
    ks = key[order]
    new = np.ones(key.shape[0], bool)
    new[1:] = np.any(ks[1:] != ks[:-1], axis=1)
    return order, new
