"""The ingredients of the tube construction that do not depend on how N_t is chosen: the closed
loop Phi = A + B F, the tightenings sigma_j, the terminal equilibrium xbar, the terminal set S
(finitely determined, block by block) and the lifted rows of (T_0 .. T_{N_t-1}, S). The
construction and its proof are in :mod:`.tube`'s docstring.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.linalg import null_space

from ..constraints import ConstraintSet
from ..sets.base import EMPTY_TOL, UnboundedError
from ..sets.lp import LPCount, normalise_rows, support_many
from ..sets.polytope import Box
from .result import W_INFLATION, BudgetExceeded, NotConverged, RCIBudget, RCIError, Unbounded

__all__ = ["Clock", "Tube", "make_tube", "extend", "terminal_blocks", "raise_if_too_large", "check_bounded",
           "lifted_rows", "reach_limit", "sigma_series", "SIGMA_TOL", "SIGMA_TERMS", "MAX_TERMINAL_BLOCKS", "RED_TOL", "REACH"]

#: largest number of terminal blocks (S is finitely determined long before for Schur Phi)
MAX_TERMINAL_BLOCKS = 2000
#: a row is dropped only when its maximum over the set is below its bound by at least this
#: (rows are unit-norm, so this is a distance); strictly redundant rows can be dropped together.
RED_TOL = 1e-9
#: a set reaching further than REACH * max_i |b_i| of K's unit rows, divided by how weakly the
#: constraints observe the state (:func:`reach_limit`), along a state counts as unbounded (:mod:`.exact` uses ARTIFICIAL_REACH * ARTIFICIAL_BOX = 0.5 * 1e3 for the exact set);
#: beyond it the LPs lose their accuracy, and the exact C is unbounded or as large anyway.
REACH = 500.0


class Clock:
    """Wall time and the budget's other limits of one construction, raising BudgetExceeded with
    the numbers; ``lp`` counts the LPs it solves (reported as ``RCIResult.lps``)."""

    def __init__(self, budget: RCIBudget):
        self.budget = budget
        self.t0 = time.perf_counter()
        self.lp = LPCount()

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def check_time(self, where: str) -> None:
        t = self.elapsed
        if t > self.budget.max_seconds:
            raise BudgetExceeded(f"implicit RCI set: {t:.3g} s spent ({where}) > max_seconds "
                                 f"{self.budget.max_seconds:g}; raise RCIBudget.max_seconds or fix a "
                                 f"shorter horizon", "max_seconds", t, self.budget.max_seconds)

    def check_rows(self, rows: int, cols: int, what: str) -> None:
        if rows > self.budget.max_rows:
            raise BudgetExceeded(f"implicit RCI set: {what} has {rows:,} rows > max_rows "
                                 f"{self.budget.max_rows:,}; raise RCIBudget.max_rows or fix a shorter "
                                 f"horizon", "max_rows", rows, self.budget.max_rows)
        nbytes = 8 * rows * max(cols, 1)
        if nbytes > self.budget.max_bytes:
            raise BudgetExceeded(f"implicit RCI set: {what} needs {nbytes:,} bytes > max_bytes "
                                 f"{self.budget.max_bytes:,}; raise RCIBudget.max_bytes or fix a shorter "
                                 f"horizon", "max_bytes", nbytes, self.budget.max_bytes)

    def check_facets(self, rows: int, what: str) -> None:
        if rows > self.budget.max_facets:
            raise BudgetExceeded(f"implicit RCI set: {what} has {rows:,} rows > max_facets "
                                 f"{self.budget.max_facets:,}; raise RCIBudget.max_facets",
                                 "max_facets", rows, self.budget.max_facets)


@dataclass(eq=False)
class Tube:
    """Everything of the construction that does not depend on N_t; the lists of powers and
    tightenings grow on demand (:func:`extend`)."""

    n: int
    m: int
    F: np.ndarray
    Phi: np.ndarray
    M: np.ndarray            # rows of K in closed loop, G + H F (r x n)
    H: np.ndarray            # r x m
    g: np.ndarray
    MPhi: list               # M Phi^i
    MPhiB: list              # M Phi^i B
    sigma: list              # sigma_i (inflated W_x), sigma_0 = 0
    W: object                # the inflated W_x (Box)
    x_bar: np.ndarray
    g_bar: np.ndarray        # g - G x_bar
    room: float              # min_r (g - G xbar - sigma_inf)_r
    #: the corrections T_i of :mod:`.tube_response` (L x m x n_w; None: the fixed-gain tube) and the
    #: response delta_i they give (n x n_w each, grown with the lists above)
    T: np.ndarray | None = None
    delta: list | None = None
    #: the reach beyond which a set of this tube counts as unbounded (:func:`reach_limit`)
    reach: float = np.inf

    @property
    def L(self) -> int:
        """Steps with a correction (0 for the fixed-gain tube): N_t must be at least this."""
        return 0 if self.T is None else self.T.shape[0]

    def response_row(self, i: int) -> np.ndarray:
        """M delta_i + H T_i: the rows' response at step i to a unit disturbance (T given)."""
        R = self.M @ self.delta[i]
        return R + self.H @ self.T[i] if i < self.L else R


#: the construction sums sigma_inf until a term is below this fraction of max(1, the sum)
SIGMA_TOL = 1e-15
#: and at most this many terms
SIGMA_TERMS = 100_000


def sigma_series(M: np.ndarray, Phi: np.ndarray, W: Box, B_w: np.ndarray, rel_tol: float = SIGMA_TOL,
                 floor: float = 1.0, max_terms: int = SIGMA_TERMS, deadline: float = np.inf
                 ) -> tuple[np.ndarray, bool]:
    """(sum_{i>=0} h_W((M Phi^i B_w)'), settled): summed until a term is at most ``rel_tol`` times
    max(``floor``, the sum); ``settled`` False when ``max_terms`` or ``deadline`` (perf_counter,
    checked every 256 terms) came first (the partial sum is returned). The tail of a Schur matrix
    decays geometrically. One series for the construction (:func:`make_tube`) and the scores of
    :mod:`.tube_gain`."""
    n = Phi.shape[0]
    Pk = np.eye(n)
    s = np.zeros(M.shape[0])
    for i in range(max_terms):
        term = W.linear_image_support(M @ Pk, B_w)
        s = s + term
        Pk = Phi @ Pk
        if i > n and np.max(np.abs(term)) <= rel_tol * max(floor, float(np.max(np.abs(s)))):
            return s, True
        if i % 256 == 255 and time.perf_counter() > deadline:
            return s, False
    return s, False


def make_tube(cs: ConstraintSet, F: np.ndarray, clock: Clock, T: np.ndarray | None = None,
              sigma_inf: np.ndarray | None = None) -> Tube | str:
    """Powers, the tightening's limit sigma_inf and the terminal equilibrium xbar; a message
    instead when no equilibrium has room for sigma_inf (the inner approximation is empty).
    ``T``: the corrections of :mod:`.tube_response` (sigma from the corrected response).
    ``sigma_inf``: the fixed-gain tube's limit when the caller has it already, summed by
    :func:`sigma_series` with its defaults (the choice of the gain did: :mod:`.tube_gain`)."""
    mdl = cs.model
    n, m = mdl.n, mdl.m
    Phi = mdl.A + mdl.B @ F
    rho = float(np.max(np.abs(np.linalg.eigvals(Phi))))
    if rho >= 1.0:
        raise RCIError(f"the LQR gain does not stabilise the incremental model (spectral radius "
                       f"{rho:.6g}); check Q >= 0, R > 0 and stabilisability of (A_m, B_m)")
    G, H, g = cs.K.A[:, :n], cs.K.A[:, n:], cs.K.b
    M = G + H @ F
    W = Box(cs.W_x.center, cs.W_x.half * (1.0 + W_INFLATION))
    MPhi, MPhiB, sigma = [M], [M @ mdl.B], [np.zeros_like(g)]
    # sigma_inf: sum until the terms are negligible; the tail of a Schur matrix decays geometrically
    s = np.zeros_like(g)
    delta = None
    if T is None:
        s = sigma_inf if sigma_inf is not None else sigma_series(M, Phi, W, mdl.B_w)[0]
    else:
        # delta_0 = B_w, delta_{i+1} = Phi delta_i + B T_i (T_i = 0 for i >= L)
        I_w = np.eye(mdl.B_w.shape[1])
        delta = [mdl.B_w.copy()]
        d = delta[0]
        for i in range(SIGMA_TERMS):
            corr = i < T.shape[0]
            term = W.linear_image_support(M @ d + H @ T[i] if corr else M @ d, I_w)
            s = s + term
            d = Phi @ d + mdl.B @ T[i] if corr else Phi @ d
            if i > T.shape[0] + n and np.max(np.abs(term)) <= SIGMA_TOL * max(1.0, float(np.max(np.abs(s)))):
                break
    sigma_inf = s
    # the terminal equilibrium: the origin if it has room, else the one with the most room
    E = null_space(mdl.A - np.eye(n))
    slack0 = float(np.min(g - sigma_inf))
    q = E.shape[1]
    best_t, best_x = -np.inf, np.zeros(n)
    if q:
        A_lp = np.hstack([G @ E, np.ones((G.shape[0], 1))])
        st, v, y, _ = clock.lp.solve(A_lp, g - sigma_inf, np.r_[np.zeros(q), 1.0])
        if st == 0:
            best_t, best_x = v, E @ y[:q]
        elif st == 3:
            raise Unbounded("the constraints do not bound the equilibria of (17a)")
    if slack0 > EMPTY_TOL and slack0 >= 0.5 * best_t:
        x_bar, room = np.zeros(n), slack0
    else:
        x_bar, room = best_x, best_t
    if not room > EMPTY_TOL:
        r = int(np.argmin(g - G @ x_bar - sigma_inf))
        return (f"row {r} of K: the disturbance response {'under the LQR gain' if T is None else 'with corrections'} "
                f"needs sigma_inf = {sigma_inf[r]:.4g} but the best equilibrium leaves only {g[r] - G[r] @ x_bar:.4g}")
    tb = Tube(n, m, F, Phi, M, H, g, MPhi, MPhiB, sigma, W, x_bar, g - G @ x_bar, room, T,
              None if T is None else delta[:1])
    tb.reach = reach_limit(cs, M, Phi)
    return tb


def reach_limit(cs: ConstraintSet, M: np.ndarray, Phi: np.ndarray) -> float:
    """REACH * max|b| / min(1, s_min), s_min the smallest singular value of the unit rows of
    M Phi^k, k < n: how weakly K's rows observe the state through the closed loop over n steps.
    A state that the constraints see only through a small gain (the difference of two slow lags
    on one output, issue 19's distillation column: s_min ~ 0.006) is bounded by them only at
    a large value, and that is no sign of unboundedness. Where the rows observe every state
    (s_min >= 1) this is REACH * max|b|, as before; s_min is floored at 1e-6 (beyond that the
    LPs lose their accuracy, and the set is unbounded or as large anyway)."""
    n = M.shape[1]
    blocks, P = [], M
    for _ in range(n):
        blocks.append(P)
        P = P @ Phi
    O = np.vstack(blocks)
    nr = np.linalg.norm(O, axis=1)
    O = O[nr > 1e-300] / nr[nr > 1e-300, None]
    s_min = float(np.linalg.svd(O, compute_uv=False)[-1]) if O.shape[0] >= n else 0.0
    return REACH * float(np.max(np.abs(cs.K.b))) / max(min(1.0, s_min), 1e-6)


def extend(tb: Tube, upto: int, B: np.ndarray, B_w: np.ndarray) -> None:
    """Grow the lists M Phi^i, M Phi^i B, sigma_i to index ``upto`` (in place):
    sigma_{i+1} = sigma_i + h_{Phi^i B_w W}(rows of M), the support of one more step of E_j."""
    while len(tb.MPhi) <= upto:
        i = len(tb.MPhi) - 1
        if tb.T is None:
            tb.sigma.append(tb.sigma[i] + tb.W.linear_image_support(tb.MPhi[i], B_w))
        else:
            tb.sigma.append(tb.sigma[i] + tb.W.linear_image_support(tb.response_row(i), np.eye(B_w.shape[1])))
            nxt_d = tb.Phi @ tb.delta[i]
            tb.delta.append(nxt_d + B @ tb.T[i] if i < tb.L else nxt_d)
        nxt = tb.MPhi[i] @ tb.Phi
        tb.MPhi.append(nxt)
        tb.MPhiB.append(nxt @ B)


def terminal_blocks(tb: Tube, N: int, grow, clock: Clock, cs: ConstraintSet) -> list[tuple[int, np.ndarray]]:
    """Blocks (k, kept rows) of S for horizon N, stacked until the next block is strictly redundant.

    In e = s - xbar: rows M Phi^k e <= g - G xbar - sigma_{N+k}. T_t = blocks 0..t; block t+1 is
    tested row by row (box bound of T_0 first, then one LP each over T_t)."""
    n = tb.n
    grow(N)
    A0, b0, _ = normalise_rows(tb.MPhi[0], tb.g_bar - tb.sigma[N])
    blocks = [(0, np.arange(A0.shape[0]))]
    A_T, b_T = A0, b0
    reach = tb.reach

    def box_of(A, b):
        bx = _box(A, b, clock)      # None while T_t is unbounded (K need not bound x)
        if bx is not None:
            # S lies in C (x = s with c_j = c_tail is feasible), so a huge S means a huge C
            raise_if_too_large(cs, tb.x_bar + bx[0] - bx[1], tb.x_bar + bx[0] + bx[1], reach,
                                "its terminal set")
        return bx

    box = box_of(A_T, b_T)
    for t in range(MAX_TERMINAL_BLOCKS):
        if box is None:
            box = box_of(A_T, b_T)
            if box is None and t > 4 * n + 20:
                raise Unbounded(f"the terminal set of the tube is unbounded after {t} blocks: the "
                                f"constraints do not bound the state through the closed loop (so "
                                f"neither C nor its inner approximation is bounded); add output or "
                                f"state constraints")
        c, h = box if box is not None else (np.zeros(n), np.full(n, np.inf))
        k = t + 1
        grow(N + k)
        a, rhs, nr = normalise_rows(tb.MPhi[k], tb.g_bar - tb.sigma[N + k])
        zero = nr <= 1e-14 * max(1.0, float(np.max(np.linalg.norm(tb.M, axis=1))))
        if np.any(zero & (tb.g_bar - tb.sigma[N + k] < 0)):
            raise RCIError("terminal set empty although the equilibrium has room (numerical); report it")
        with np.errstate(invalid="ignore"):
            cand = np.flatnonzero(~zero & ~(a @ c + np.abs(a) @ h <= rhs - RED_TOL))
        keep = []
        for i in cand:
            st, v, _, _ = clock.lp.solve(A_T, b_T, a[i])
            if st != 0 or v > rhs[i] - RED_TOL:
                keep.append(i)
        if not keep:
            return blocks
        keep = np.array(keep)
        blocks.append((k, keep))
        A_T, b_T = np.vstack([A_T, a[keep]]), np.r_[b_T, rhs[keep]]
        clock.check_facets(A_T.shape[0], f"the terminal set (N_t = {N}, {k + 1} blocks)")
        clock.check_time(f"terminal set, N_t = {N}, block {k}")
    raise NotConverged(f"terminal set not finitely determined after {MAX_TERMINAL_BLOCKS} blocks "
                       f"(N_t = {N}); the closed loop Phi = A + B F is too slow")


def _box(A: np.ndarray, b: np.ndarray, clock: Clock) -> tuple[np.ndarray, np.ndarray] | None:
    """(centre, half-widths) of the bounding box of {A y <= b}, None if it is unbounded."""
    I = np.eye(A.shape[1])
    try:
        hi = support_many(A, b, I, clock.lp)[0]
        lo = -support_many(A, b, -I, clock.lp)[0]
    except UnboundedError:
        return None
    return (hi + lo) / 2, (hi - lo) / 2


def raise_if_too_large(cs: ConstraintSet, lo: np.ndarray, hi: np.ndarray, reach: float, what: str) -> None:
    bad = [("+" if sgn > 0 else "-") + cs.model.coordinate_name(j)
           for j in range(lo.size) for sgn, v in ((1.0, hi[j]), (-1.0, -lo[j])) if not v < reach]
    if bad:
        raise Unbounded(f"the implicit RCI set ({what}) is unbounded or reaches beyond {reach:.3g} "
                        f"({REACH:g} times K's largest bound, over how weakly K observes the state) along {', '.join(bad)}: the constraints "
                        f"do not bound these states; add output or state constraints")


def check_bounded(cs: ConstraintSet, A: np.ndarray, b: np.ndarray, n: int, clock: Clock, reach: float) -> None:
    """Unbounded naming the states along which the lifted set's projection is unbounded (or
    reaches beyond REACH times K's largest bound)."""
    hi, lo = np.empty(n), np.empty(n)
    for j in range(n):
        d = np.zeros(A.shape[1])
        d[j] = 1.0
        hi[j] = clock.lp.solve(A, b, d)[1]
        d[j] = -1.0
        lo[j] = -clock.lp.solve(A, b, d)[1]
    raise_if_too_large(cs, lo, hi, reach, "lifted")


def lifted_rows(tb: Tube, N: int, blocks, clock: Clock) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows (A_x, A_z, b) of (T_0..T_{N-1}) and S for horizon N (not normalised)."""
    n, m = tb.n, tb.m
    r = tb.M.shape[0]
    n_term = sum(len(rows) for _, rows in blocks)
    total = N * r + n_term
    clock.check_rows(total, n + N * m, f"the lifted polytope (N_t = {N})")
    Ax = np.zeros((total, n))
    Az = np.zeros((total, N * m))
    b = np.zeros(total)
    for j in range(N):
        sl = slice(j * r, (j + 1) * r)
        Ax[sl] = tb.MPhi[j]
        for l in range(j):
            Az[sl, l * m:(l + 1) * m] = tb.MPhiB[j - 1 - l]
        Az[sl, j * m:(j + 1) * m] = tb.H
        b[sl] = tb.g - tb.sigma[j]
    row = N * r
    for k, rows in blocks:
        sl = slice(row, row + len(rows))
        Ax[sl] = tb.MPhi[k + N][rows]
        for l in range(N):
            Az[sl, l * m:(l + 1) * m] = tb.MPhiB[k + N - 1 - l][rows]
        # M Phi^k (s_N - xbar) <= g - G xbar - sigma_{N+k}
        b[sl] = (tb.g_bar - tb.sigma[N + k])[rows] + tb.MPhi[k][rows] @ tb.x_bar
        row += len(rows)
    return Ax, Az, b
