"""Offline removal of the rows of the MPC's (18d) that are implied by the others, the Delta u box
and x_0 in C (:func:`prune_rows`), within a time budget: rows not examined in time are kept, which
is always sound (more rows describing the same set).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog

from ..sets.polytope import Polytope

__all__ = ["prune_rows", "PruneResult", "DEFAULT_PRUNE_BUDGET_S", "PRUNE_TOL"]

log = logging.getLogger(__name__)

#: time budget of ``prune="auto"`` (seconds, counted from the start of the pruning)
DEFAULT_PRUNE_BUDGET_S = 2.0
#: a row counts as implied when its maximum over the others exceeds its bound by at most this
#: (rows are normalised, so it is a distance in the (z, x_0) space)
PRUNE_TOL = 1e-9
#: progress lines during pruning, at most one per this many seconds
PROGRESS_EVERY_S = 1.0


@dataclass(frozen=True)
class PruneResult:
    """Outcome of :func:`prune_rows`: which rows stay, how many were examined, how long it took."""

    keep: np.ndarray
    examined: int
    seconds: float
    complete: bool
    lps: int


def prune_rows(M: np.ndarray, S: np.ndarray, g: np.ndarray, C: Polytope, z_lo, z_hi,
               budget_s: float | None = DEFAULT_PRUNE_BUDGET_S) -> PruneResult:
    """Rows of M z + S x_0 <= g implied, for every x_0 in C, by the others and z_lo <= z <= z_hi.

    Removing them leaves the feasible set of (18d) unchanged at every x_0 in C. In order:

    1. rows with a zero normal and g >= 0; exact duplicates (same normalised row, the smallest
       bound is kept);
    2. interval test: max over the z box of M_i z plus the support of C at S_i is <= g_i;
    3. one LP per remaining row, max a_i y over y = (z, x_0) subject to a set R of rows known to
       be facets (Clarkson's method: when the maximiser violates row i, the ray from an interior
       point towards it crosses a facet first, which joins R; rows of C count as candidates too).
       The LPs are warm-started simplex solves on one HiGHS model whose row bounds are switched.
       Without an interior point (a flat feasible set) each row is tested against all others.

    Steps 1-2 take milliseconds to a few tenths of a second and are always done. Step 3 stops
    once ``budget_s`` seconds have passed since the call began (None: no limit), so the call takes
    at most about ``budget_s`` plus one LP; the rows not examined by then are kept, which is always
    sound (more rows describing the same set). A progress line is logged every
    :data:`PROGRESS_EVERY_S` seconds and a summary when the call took longer than that or ran out
    of budget. Returns a :class:`PruneResult`.
    """
    t0 = time.perf_counter()
    M, S, g = np.asarray(M, float), np.asarray(S, float), np.asarray(g, float)
    z_lo, z_hi = np.asarray(z_lo, float), np.asarray(z_hi, float)
    r, nz = M.shape
    keep = np.ones(r, bool)
    if r == 0:
        return PruneResult(keep, 0, time.perf_counter() - t0, True, 0)
    Y = np.hstack([M, S])
    nr = np.linalg.norm(Y, axis=1)
    zero = nr < 1e-12
    keep[zero & (g >= 0)] = False          # 0 <= g: always true; 0 <= g < 0 stays (infeasible)
    live = ~zero
    Yn = np.zeros_like(Y)
    gn = np.zeros_like(g)
    Yn[live] = Y[live] / nr[live, None]
    gn[live] = g[live] / nr[live]
    # 1. duplicates: rows equal after normalisation; the first with the smallest bound is kept
    idx = np.flatnonzero(live)
    if idx.size > 1:
        _, inv = np.unique(np.round(Yn[idx], 12), axis=0, return_inverse=True)
        inv = inv.ravel()
        order = np.lexsort((gn[idx], inv))          # by group, then by bound
        first = np.ones(idx.size, bool)
        first[1:] = inv[order][1:] != inv[order][:-1]
        keep[idx[order[~first]]] = False
    # 2. interval test over the z box and the support of C
    Mn, Sn = Yn[:, :nz], Yn[:, nz:]
    zmax = np.maximum(Mn * z_hi, Mn * z_lo).sum(axis=1)
    excess = zmax + C.support(Sn) - gn
    keep[live & (excess <= PRUNE_TOL)] = False
    cand = np.flatnonzero(keep & live)
    cand = cand[np.argsort(excess[cand], kind="stable")]   # likeliest implied first
    examined_cheap = r - cand.size
    if cand.size == 0:
        return PruneResult(keep, r, time.perf_counter() - t0, True, 0)
    # 3. LPs
    deadline = None if budget_s is None else t0 + float(budget_s)
    if deadline is not None and time.perf_counter() >= deadline:
        return PruneResult(keep, examined_cheap, time.perf_counter() - t0, False, 0)
    lp = _RowLP(Yn[cand], gn[cand], C, z_lo, z_hi)
    done, kept_lp, complete = lp.run(deadline, t0, r, examined_cheap)
    keep[cand[done & ~kept_lp]] = False
    examined = examined_cheap + int(done.sum())
    seconds = time.perf_counter() - t0
    if seconds > PROGRESS_EVERY_S or not complete:
        log.info("MPC row pruning: %d of %d rows kept, %d examined, %d LPs, %.2f s%s", int(keep.sum()), r,
                 examined, lp.lps, seconds, "" if complete else " (budget reached; the rest are kept)")
    return PruneResult(keep, examined, seconds, complete, lp.lps)


class _RowLP:
    """Redundancy LPs over y = (z, x_0): rows A y <= b (candidates first, then C's rows), with the
    z box and C's bounding box (implied by x_0 in C) as variable bounds, so every LP is bounded."""

    def __init__(self, A_cand, b_cand, C: Polytope, z_lo, z_hi):
        self.k = A_cand.shape[0]
        nz = z_lo.size
        self.nz = nz
        self.A = np.vstack([A_cand, np.hstack([np.zeros((C.n_rows, nz)), C.A])])
        self.b = np.concatenate([b_cand, C.b])
        x_lo, x_hi = C.bounding_box()
        self.lo = np.concatenate([z_lo, x_lo])
        self.hi = np.concatenate([z_hi, x_hi])
        self.lps = 0
        self.y0 = self._interior()
        self.in_R = np.zeros(self.A.shape[0], bool)
        self.lp = _HighsLP.create(self.lo, self.hi) or _LinprogLP(self.lo, self.hi)
        if self.y0 is None:   # sequential: each row against all rows still in
            self.in_R[:] = True
            self.lp.add(self.A, self.b, np.arange(self.A.shape[0]))

    def _interior(self):
        """Chebyshev centre of {A y <= b, bounds} (rows are unit norm); None if the set is flat."""
        A, ny = self.A, self.A.shape[1]
        E = np.eye(ny)
        Ab = np.vstack([A, E, -E])
        bb = np.concatenate([self.b, self.hi, -self.lo])
        res = linprog(np.r_[np.zeros(ny), -1.0], A_ub=np.hstack([Ab, np.ones((Ab.shape[0], 1))]), b_ub=bb,
                      bounds=[(None, None)] * ny + [(None, 1.0)], method="highs")
        self.lps += 1
        if res.status != 0 or res.x[-1] <= 1e-9:
            return None
        return res.x[:ny]

    def run(self, deadline, t0: float, r_total: int, examined0: int):
        """Test the candidates in order; returns (examined mask, kept mask, complete)."""
        k, A, b, lp = self.k, self.A, self.b, self.lp
        done = np.zeros(k, bool)
        kept = np.zeros(k, bool)
        last = time.perf_counter()
        clarkson = self.y0 is not None
        for i in range(k):
            if done[i]:             # found to be a facet by an earlier ray
                continue
            while True:
                now = time.perf_counter()
                if deadline is not None and now >= deadline:
                    return done, kept, False
                if now - last >= PROGRESS_EVERY_S:
                    last = now
                    log.info("MPC row pruning: %d of %d rows examined, %d LPs, %.1f s",
                             examined0 + int(done.sum()), r_total, self.lps, now - t0)
                if not clarkson:
                    lp.set_upper(i, np.inf)
                self.lps += 1
                val, y = lp.maximise(A[i])
                if val <= b[i] + PRUNE_TOL:         # implied: stays out of the LPs
                    self.in_R[i] = False
                    done[i] = True
                    break
                if not clarkson or y is None:      # not implied (or the LP failed): keep
                    if not clarkson:
                        lp.set_upper(i, b[i])
                    kept[i] = done[i] = True
                    break
                hits = self._ray(y)
                new = np.flatnonzero(hits & ~self.in_R)
                if new.size == 0:                  # cannot happen in exact arithmetic: keep
                    new = np.array([i])
                    hits[i] = True
                lp.add(A, b, new)
                self.in_R[new] = True
                fac = new[new < k]
                kept[fac] = done[fac] = True
                if hits[i]:
                    break
        return done, kept, True

    def _ray(self, y: np.ndarray) -> np.ndarray:
        """Rows first crossed on the segment from the interior point to y (ties: all of them)."""
        d = y - self.y0
        ad = self.A @ d
        slack = self.b - self.A @ self.y0
        t = np.full(ad.size, np.inf)
        pos = ad > 1e-14
        t[pos] = slack[pos] / ad[pos]
        tmin = t.min()
        if not np.isfinite(tmin):
            return np.zeros(ad.size, bool)
        return t <= tmin + 1e-9


class _LinprogLP:
    """The LPs with scipy's linprog (a fresh HiGHS solve each time): the fallback backend."""

    def __init__(self, lo, hi):
        self.bounds = list(zip(lo, hi))
        self.rows, self.A, self.ub = [], {}, {}

    def add(self, A, b, idx):
        for j in idx:
            j = int(j)
            self.rows.append(j)
            self.A[j], self.ub[j] = A[j], float(b[j])

    def set_upper(self, j, value):
        self.ub[int(j)] = float(value)

    def maximise(self, a):
        act = [j for j in self.rows if np.isfinite(self.ub[j])]
        A_ub = np.array([self.A[j] for j in act]).reshape(len(act), a.size) if act else None
        b_ub = np.array([self.ub[j] for j in act]) if act else None
        res = linprog(-a, A_ub=A_ub, b_ub=b_ub, bounds=self.bounds, method="highs")
        if res.status != 0:
            return np.inf, None
        return float(-res.fun), res.x


class _HighsLP:
    """One HiGHS model for all redundancy LPs: rows are added as they join the set and switched
    off with an infinite bound, the objective changes, and each LP is a simplex solve warm-started
    from the previous basis (a fresh ``linprog`` costs about 1.6 ms of set-up alone). Uses scipy's
    bundled HiGHS bindings (``scipy.optimize._highspy``, private): :meth:`create` returns None
    when they are missing or have changed, and ``linprog`` is used instead."""

    def __init__(self, h, core, n_cols: int):
        self.h, self.core = h, core
        self.inf = core.kHighsInf
        self.cols = np.arange(n_cols, dtype=np.int32)
        self.pos: dict[int, int] = {}     # our row index -> HiGHS row index

    @classmethod
    def create(cls, lo, hi):
        try:
            import scipy.optimize._highspy._core as core

            h = core._Highs()
            for opt, val in (("output_flag", False), ("presolve", "off"),
                             ("primal_feasibility_tolerance", 1e-9), ("dual_feasibility_tolerance", 1e-9)):
                if h.setOptionValue(opt, val) == core.HighsStatus.kError:
                    return None
            inf = core.kHighsInf
            n = len(lo)
            lo = np.where(np.isfinite(lo), lo, -inf).astype(float)
            hi = np.where(np.isfinite(hi), hi, inf).astype(float)
            empty_i, empty_v = np.zeros(0, np.int32), np.zeros(0)
            if h.addCols(n, np.zeros(n), lo, hi, 0, np.zeros(n, np.int32), empty_i, empty_v) == core.HighsStatus.kError:
                return None
        except (ImportError, AttributeError, TypeError):   # bindings missing or changed
            return None
        return cls(h, core, n)

    def add(self, A, b, idx):
        h, inf = self.h, self.inf
        for j in idx:
            j = int(j)
            row = A[j]
            nzi = np.flatnonzero(row).astype(np.int32)
            self.pos[j] = len(self.pos)
            h.addRow(-inf, float(b[j]), nzi.size, nzi, row[nzi].astype(float))

    def set_upper(self, j, value):
        self.h.changeRowBounds(self.pos[int(j)], -self.inf, float(value) if np.isfinite(value) else self.inf)

    def maximise(self, a):
        h, core = self.h, self.core
        h.changeColsCost(self.cols.size, self.cols, -a)
        if h.run() == core.HighsStatus.kError or h.getModelStatus() != core.HighsModelStatus.kOptimal:
            return np.inf, None
        y = np.array(h.getSolution().col_value)
        return float(a @ y), y
