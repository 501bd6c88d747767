"""The choice of the tube's horizon N_t by the sandwich F_N c F_inf c R_N of nominal sets
(:mod:`.tube`'s docstring, "Choice of N_t"): supports along test directions by sparse LPs
(PIQP), never part of a proof (the certificate checks the set that is built).
"""

from __future__ import annotations

import logging
import time

import numpy as np
import piqp
import scipy.sparse as sp

from ..constraints import ConstraintSet
from ..sets.lp import LPFailed, normalise_rows
from .result import Unbounded
from .tube_sets import Clock, Tube, check_bounded, lifted_rows, raise_if_too_large, terminal_blocks

__all__ = ["Nominal", "choose_horizon", "directions", "pairs", "n_random_directions", "GROWTH_TOL", "PATIENCE",
           "MAX_HORIZON", "RANDOM_DIRECTIONS_MIN", "SEARCH_EPS"]

log = logging.getLogger(__name__)

#: N_t is the first horizon at which the nominal sets F_N (with the terminal set) and R_N (the
#: tightened constraints of N steps only; F_N c F_inf c R_N) agree to this fraction of the width
#: along every test direction; if they never do up to MAX_HORIZON, the first N whose F_N is within
#: this fraction of F_MAX_HORIZON (``PATIENCE`` steps below it: "still growing" otherwise).
GROWTH_TOL = 1e-3
PATIENCE = 2
#: at least this many random test directions (and their opposites) besides the axes
RANDOM_DIRECTIONS_MIN = 12
#: and at most this many (each costs a sparse LP per horizon tried: 10 ms at n = 23, N_t = 30)
RANDOM_DIRECTIONS_MAX = 24
#: largest N_t tried by the automatic choice
MAX_HORIZON = 60
#: PIQP's tolerances for the support LPs of the horizon search (a heuristic, never part of a proof)
SEARCH_EPS = 1e-8


def directions(n: int) -> np.ndarray:
    """Test directions for the choice of N_t: the axes and N_RANDOM_DIRECTIONS(n) fixed random unit
    vectors, both signs (rows k and n + k, 2n + k and 2n + q + k are opposite). The axes alone
    miss growth where the state boxes of K are reached at once; the random directions see it."""
    q = n_random_directions(n)
    rng = np.random.default_rng(12345)
    R = rng.normal(size=(q, n))
    R /= np.linalg.norm(R, axis=1)[:, None]
    I = np.eye(n)
    return np.vstack([I, -I, R, -R])


def n_random_directions(n: int) -> int:
    """How many random test directions (each with its opposite) the choice of N_t uses."""
    return min(max(2 * n, RANDOM_DIRECTIONS_MIN), RANDOM_DIRECTIONS_MAX)


def pairs(n: int) -> list[tuple[int, int]]:
    """Opposite rows of :func:`directions` (their supports add up to the width)."""
    q = n_random_directions(n)
    return [(k, n + k) for k in range(n)] + [(2 * n + k, 2 * n + q + k) for k in range(q)]


class Nominal:
    """The nominal sets of horizon N in sparse form, for the choice of N_t:

        R_N = {x : exists c, M s_j + H c_j <= g - sigma_j, j < N}     (T_0 .. T_{N-1})
        F_N = {x in R_N with s_N in S}                               (the projection of the lifted set)

    with s_0 = x and s_{j+1} = Phi s_j + B c_j kept as equalities (variables s_0..s_N, c_0..c_{N-1}),
    so an LP iteration costs O(N), not the condensed form's O(N^2). F_N grows and R_N shrinks with
    N and F_N c F_inf c R_N for every N (a point of F_inf meets T_0..T_{N-1}), so
    h_R_N - h_F_N bounds what any longer horizon can still add along a direction.

    Supports along directions of x by PIQP (sparse interior point, tolerance SEARCH_EPS); a solve
    that PIQP does not finish falls back to DAQP on the condensed rows, and an unbounded F_N is
    confirmed there (Unbounded naming the states). Nothing here is part of a proof: it only
    chooses N_t (the certificate checks the set that is built)."""

    def __init__(self, tb: Tube, N: int, blocks, B: np.ndarray, clock: Clock, cs: ConstraintSet):
        n, m, r = tb.n, tb.m, tb.M.shape[0]
        self.tb, self.N, self.blocks, self.clock, self.cs = tb, N, blocks, clock, cs
        n_term = sum(len(rows) for _, rows in blocks)
        self.rows = N * r + n_term
        clock.check_rows(self.rows, n + N * m, f"the lifted polytope (N_t = {N})")
        ns = (N + 1) * n
        nv = ns + N * m
        self.n, self.nv = n, nv
        jn, jm = np.arange(N) * n, ns + np.arange(N) * m

        def block(r0, c0, V):
            """COO entries of the blocks V (k x p) at rows r0[j] + (0..k), columns c0[j] + (0..p)."""
            k, p = V.shape
            R_ = np.broadcast_to(r0[:, None, None] + np.arange(k)[None, :, None], (len(r0), k, p))
            C_ = np.broadcast_to(c0[:, None, None] + np.arange(p)[None, None, :], (len(r0), k, p))
            V_ = np.broadcast_to(V, (len(r0), k, p))
            return R_.ravel(), C_.ravel(), V_.ravel()

        # s_{j+1} - Phi s_j - B c_j = 0
        parts = [(np.arange(N * n), n + np.arange(N * n), np.ones(N * n)),
                 block(jn, jn, -tb.Phi), block(jn, jm, -B)]
        self.Aeq = sp.csc_matrix((np.concatenate([p[2] for p in parts]),
                                  (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]))),
                                 shape=(N * n, nv))
        self.Aeq.eliminate_zeros()
        # unit rows: M s_j + H c_j <= g - sigma_j, then S on s_N
        nr = np.linalg.norm(np.hstack([tb.M, tb.H]), axis=1)
        live = nr > 0
        Mn, Hn, rl = tb.M[live] / nr[live, None], tb.H[live] / nr[live, None], int(live.sum())
        jr = np.arange(N) * rl
        parts = [block(jr, jn, Mn), block(jr, jm, Hn)]
        hT = ((tb.g[None, :] - np.array(tb.sigma[:N]))[:, live] / nr[live]).ravel()
        At = np.vstack([tb.MPhi[k][rows] for k, rows in blocks])
        bt = np.concatenate([(tb.g_bar - tb.sigma[N + k])[rows] + tb.MPhi[k][rows] @ tb.x_bar for k, rows in blocks])
        At, bt, _ = normalise_rows(At, bt)
        parts.append(block(np.array([N * rl]), np.array([N * n]), At))
        self.nT = N * rl
        self.G = sp.csc_matrix((np.concatenate([p[2] for p in parts]),
                                (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]))),
                               shape=(N * rl + At.shape[0], nv))
        self.G.eliminate_zeros()
        self.h = np.r_[hT, bt]
        self._solvers: dict[str, object] = {}
        self._dense = None
        self.lps = 0
        #: chosen by a horizon search that reached its time share (the largest N built so far)
        self.truncated = False

    def dense(self) -> tuple[np.ndarray, np.ndarray]:
        """The condensed lifted rows (unit norm) of this horizon."""
        if self._dense is None:
            Ax, Az, b = lifted_rows(self.tb, self.N, self.blocks, self.clock)
            A, b, _ = normalise_rows(np.hstack([Ax, Az]), b)
            self._dense = (np.ascontiguousarray(A), b)
        return self._dense

    def _solver(self, which: str):
        s = self._solvers.get(which)
        if s is None:
            G, h = (self.G, self.h) if which == "F" else (self.G[: self.nT], self.h[: self.nT])
            s = piqp.SparseSolver()
            s.settings.verbose = False
            s.settings.eps_abs = s.settings.eps_rel = SEARCH_EPS
            s.settings.eps_duality_gap_abs = s.settings.eps_duality_gap_rel = SEARCH_EPS
            s.settings.preconditioner_reuse_on_update = True
            s.setup(sp.csc_matrix((self.nv, self.nv)), np.zeros(self.nv), self.Aeq, np.zeros(self.Aeq.shape[0]),
                    G.tocsc(), np.full(G.shape[0], -np.inf), h.copy())
            self._solvers[which] = s
        return s

    def support(self, d: np.ndarray, which: str) -> float:
        """max d'x over F_N (``which="F"``) or R_N ("R"); inf if R_N is unbounded along d (an
        unbounded F_N raises Unbounded)."""
        self.lps += 1
        self.clock.lp.n += 1
        s = self._solver(which)
        c = np.zeros(self.nv)
        c[: self.n] = -d
        s.update(c=c)
        status = s.solve()
        if status == piqp.PIQP_SOLVED:
            return float(d @ np.asarray(s.result.x)[: self.n])
        # not finished (or unbounded): DAQP on the condensed rows decides
        A, b = self.dense()
        if which == "R":
            A, b = A[: self.N * self.tb.M.shape[0]], b[: self.N * self.tb.M.shape[0]]
        st, v, _, _ = self.clock.lp.solve(A, b, np.r_[d, np.zeros(A.shape[1] - self.n)])
        if st == 0:
            return v
        if st == 3 and which == "R":
            return np.inf
        if st == 3:
            check_bounded(self.cs, *self.dense(), self.n, self.clock, self.tb.reach)
            raise Unbounded("the lifted set is unbounded in a direction that must be bounded")
        raise LPFailed(f"support LP of the horizon search failed (PIQP {status}, DAQP/HiGHS status {st})")


class _SearchTime(Exception):
    """The horizon search reached its share of the budget."""


def choose_horizon(tb: Tube, cs: ConstraintSet, grow, clock: Clock, horizon: int | None,
                    progress: bool, deadline: float = np.inf, min_horizon: int = 0) -> tuple[int, bool, list, Nominal]:
    """(N_t, still growing, lifted rows per N tried, the nominal sets of N_t).

    ``horizon`` given: that N. Otherwise (see the module docstring):

    1. top = the first N of 1, 2, 4, .., MAX_HORIZON with h_R_N(d) - h_F_N(d) <= GROWTH_TOL *
       width_d for every test direction d (width of F_N along d and -d), else MAX_HORIZON;
    2. the smallest N <= top with h_F_top(d) - h_F_N(d) <= GROWTH_TOL * width_d (bisection; the
       predicate is monotone in N since F_N grows);
    3. N_t = min(N + PATIENCE, MAX_HORIZON); "still growing" when the gap of 1 never closed and
       N > MAX_HORIZON - PATIENCE.

    A probe stops at the first pair of directions that fails (tried first at the next probe), and
    a pair that passed at some N is not tested again above it, so a failing probe costs a few LPs.
    The first set tried is checked for boundedness along the axes, the chosen one against REACH.

    ``deadline`` (perf_counter): the search's share of the budget. Every N gives a certified RCI set
    (N only decides how large), so a search that reaches it takes the largest N but one whose
    nominal sets it has built so far (the largest is the one that ran into the deadline, and its
    certificate would cost the most) instead of failing the budget."""
    n = tb.n
    D = directions(n)
    pairs_ = pairs(n)
    B = cs.model.B
    nominal: dict[int, Nominal] = {}
    history: list[int] = []
    reach = tb.reach

    def nom(N: int) -> Nominal:
        if N not in nominal:
            clock.check_time(f"N_t = {N}")
            blocks = terminal_blocks(tb, N, grow, clock, cs)
            nominal[N] = Nominal(tb, N, blocks, B, clock, cs)
            history.append(nominal[N].rows)
            if len(nominal) == 1:
                check_bounded(cs, *nominal[N].dense(), n, clock, tb.reach)
        return nominal[N]

    sup: dict[tuple[int, str, int], float] = {}
    searching = True        # the deadline applies to the search only

    def h(N: int, which: str, k: int) -> float:
        key = (N, which, k)
        if key not in sup:
            clock.check_time(f"horizon search, N_t = {N}")
            if searching and nominal and time.perf_counter() > deadline:
                raise _SearchTime
            sup[key] = nom(N).support(D[k], which)
        return sup[key]

    def tester(pred_pair):
        """ok(N): pred_pair(N, p) for every pair p (non-decreasing in N for both predicates used
        here). Stops at the first pair that fails (tried first next time); a pair that passed at
        some N is not tested again at or above it."""
        order = list(range(len(pairs_)))
        passed: dict[int, int] = {}

        def ok(N: int) -> bool:
            for pos, p in enumerate(order):
                if passed.get(p, MAX_HORIZON + 1) <= N:
                    continue
                if not pred_pair(N, p):
                    order.insert(0, order.pop(pos))
                    return False
                passed[p] = N
            return True
        return ok

    def closed(N: int, p: int) -> bool:
        i, j = pairs_[p]
        width = max(h(N, "F", i) + h(N, "F", j), 1e-12)
        return all(h(N, "R", k) - h(N, "F", k) <= GROWTH_TOL * width for k in (i, j))

    def near(top: int):
        def pred(N: int, p: int) -> bool:
            i, j = pairs_[p]
            width = max(h(top, "F", i) + h(top, "F", j), 1e-12)
            return all(h(top, "F", k) - h(N, "F", k) <= GROWTH_TOL * width for k in (i, j))
        return pred

    stalled = truncated = False
    if horizon is not None:
        N = int(horizon)
    else:
        def search() -> tuple[int, bool]:
            # 1. the first N = 1, 2, 4, .., MAX_HORIZON where the sandwich closes: F_top is then
            #    within GROWTH_TOL of F_inf along every test direction
            ok, top = tester(closed), None
            N = 1
            while top is None:
                if ok(N):
                    top = N
                elif N >= MAX_HORIZON:
                    break
                N = min(2 * N, MAX_HORIZON)
            sandwich = top is not None
            top = MAX_HORIZON if top is None else top
            # 2. the shortest horizon whose set is as large as F_top, by bisection (R_N converges
            #    slowly where a mode is unstable, F_N often much sooner)
            ok, lo, N = tester(near(top)), 0, top
            while N - lo > 1:
                mid = (lo + N) // 2
                if ok(mid):
                    N = mid
                else:
                    lo = mid
            stalled = not sandwich and N > MAX_HORIZON - PATIENCE
            # 3. PATIENCE steps more (as many as the old criterion's small steps in a row): the set
            #    can still grow a little along directions that were not tested
            N = min(N + PATIENCE, MAX_HORIZON)
            if progress:
                log.debug("implicit RCI: N_t = %d (sandwich %s at %d) after %d horizons tried (%s), %d LPs", N,
                          "closed" if sandwich else "open", top, len(nominal), ", ".join(str(k) for k in nominal),
                          sum(v.lps for v in nominal.values()))
            return N, stalled

        try:
            N, stalled = search()
        except _SearchTime:
            # the largest N built is the one whose construction ran into the deadline, and its
            # certificate costs the most; the one before it leaves the rest of the budget its share
            built = sorted(nominal)
            N, stalled, truncated = (built[-2] if len(built) > 1 else built[-1]), True, True
            log.info("implicit RCI: the horizon search reached its share of the budget; N_t = %d, the "
                     "largest horizon but one built (the set is certified as any other, only possibly "
                     "smaller)", N)
    # the corrections of a disturbance response must fall inside the plan (tube_response: L <= N_t)
    N = max(N, int(min_horizon))
    searching = False
    final = nom(N)
    final.truncated = truncated
    if horizon is None:
        hx = np.array([h(N, "F", k) for k in range(2 * n)])
        raise_if_too_large(cs, -hx[n:], hx[:n], reach, "lifted")
    return N, stalled, history, final
