"""Small dense LPs max d'y s.t. A y <= b, as the lifted sets and the tube construction solve them,
and the multiplier bounds that make their answers rigorous.

DAQP (a dual active-set solver, also the default QP backend of the MPC) solves these small dense
LPs 30-80 times faster than ``scipy.optimize.linprog`` (measured here: 0.02 ms against 1.3 ms on
a 30 x 5 LP, 1.7 ms against 40 ms on 600 x 60) with the same optimum to 1e-14; HiGHS is the
fallback whenever DAQP does not report an optimum (:func:`solve_lp`). :class:`WarmLP` solves many
objectives on one DAQP workspace. Bounds on |y| over {A y <= b} without a bounding-box LP per
coordinate: from opposite rows (:class:`PairBox`), from one LP (:func:`box_one_lp`); with them a
multiplier vector of any accuracy gives a valid upper bound on the LP's value
(:func:`dual_bound`). :class:`LPCount` counts the LPs of one computation (reported as
``RCIResult.lps``).
"""

from __future__ import annotations

import daqp
import numpy as np
from scipy.optimize import linprog

from .base import PolytopeError, UnboundedError

__all__ = ["LPFailed", "LPCount", "solve_lp", "support_many", "normalise_rows", "WarmLP", "PairBox", "box_pairs",
           "dual_bound", "box_one_lp", "BIG"]

#: "no bound" for DAQP's lower bounds
BIG = 1e30


class LPFailed(PolytopeError):
    """Neither DAQP nor HiGHS solved an LP that has an answer."""

    code = "LP_FAILED"


class LPCount:
    """The LPs solved on behalf of one computation: :meth:`solve` counts and solves."""

    def __init__(self) -> None:
        self.n = 0

    def solve(self, A: np.ndarray, b: np.ndarray, d: np.ndarray):
        """:func:`solve_lp`, counted."""
        self.n += 1
        return solve_lp(A, b, d)


def solve_lp(A: np.ndarray, b: np.ndarray, d: np.ndarray):
    """(status, value, y, mu): status 0 solved, 2 infeasible, 3 unbounded. ``mu >= 0`` are the
    multipliers of A y <= b with A' mu = d at the optimum (up to the solver's accuracy)."""
    r = A.shape[0]
    if r == 0:
        return (0, 0.0, np.zeros(A.shape[1]), np.zeros(0)) if not np.any(d) else (3, np.inf, None, None)
    # DAQP needs C-contiguous, writeable float64 buffers (LiftedSet arrays are read-only)
    Aw = np.require(A, np.float64, ["C", "W"])
    bw = np.require(b, np.float64, ["C", "W"])
    x, f, flag, info = daqp.solve(None, -np.asarray(d, float), Aw, bw, np.full(r, -BIG), primal_tol=1e-10)
    if flag == 1:
        mu = np.maximum(np.asarray(info["lam"], float), 0.0)
        return 0, float(-f), np.asarray(x, float), mu
    # DAQP's own verdict (-1 infeasible, -3 unbounded) stands unless HiGHS solves the LP
    methods = ("highs",) if flag in (-1, -3) else ("highs", "highs-ds", "highs-ipm")
    for method in methods:
        res = linprog(-d, A_ub=A, b_ub=b, bounds=[(None, None)] * A.shape[1], method=method)
        if res.status in (2, 3):
            return res.status, (-np.inf if res.status == 2 else np.inf), None, None
        if res.status == 0:
            return 0, float(-res.fun), res.x, np.maximum(-res.ineqlin.marginals, 0.0)
    if flag == -1:
        return 2, -np.inf, None, None
    if flag == -3:
        return 3, np.inf, None, None
    raise LPFailed(f"LP failed in DAQP (exit flag {flag}) and HiGHS ({res.message})")


def support_many(A: np.ndarray, b: np.ndarray, D: np.ndarray, count: LPCount | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """max over {A y <= b} of every row of D: (values, maximisers, multipliers); the set must be
    non-empty and bounded in these directions (else PolytopeError, UnboundedError). The LPs are
    counted in ``count`` if given."""
    solve = solve_lp if count is None else count.solve
    D = np.atleast_2d(D)
    vals = np.empty(D.shape[0])
    Y = np.empty((D.shape[0], A.shape[1]))
    MU = np.empty((D.shape[0], A.shape[0]))
    for i, d in enumerate(D):
        st, v, y, mu = solve(A, b, d)
        if st == 2:
            raise PolytopeError("support of an empty set")
        if st == 3:
            raise UnboundedError("the lifted set is unbounded in a direction that must be bounded")
        vals[i], Y[i], MU[i] = v, y, mu
    return vals, Y, MU


def normalise_rows(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit-norm rows; returns (A, b, norms). Zero rows are left as they are (norm 0)."""
    nr = np.linalg.norm(A, axis=1)
    s = np.where(nr > 0, nr, 1.0)
    return A / s[:, None], b / s, nr



class WarmLP:
    """max d'y over {A y <= b} for many d on one DAQP workspace: each solve starts from the
    previous working set (about twice as fast as cold solves on these LPs). Anything but an
    optimum is re-solved cold by :func:`solve_lp`."""

    def __init__(self, A: np.ndarray, b: np.ndarray):
        self.A = np.require(A, np.float64, ["C", "W"])
        self.b = np.array(b, dtype=float)
        self.model = None
        self.lps = 0
        d = A.shape[1]
        try:
            mdl = daqp.Model()
            mdl.settings = {"eps_prox": 1e-2}
            flag, _ = mdl.setup(np.zeros((d, d)), np.zeros(d), self.A.copy(), self.b.copy(),
                                np.full(A.shape[0], -BIG))
            if flag >= 0:
                mdl.settings = {"primal_tol": 1e-10, "eps_prox": 1e-2}
                self.model = mdl
        except Exception:          # noqa: BLE001 - no workspace: cold solves
            self.model = None

    def max(self, d: np.ndarray) -> tuple[int, float, np.ndarray | None]:
        """(status, value, multipliers) as :func:`solve_lp` (counted in ``lps``)."""
        self.lps += 1
        if self.model is not None and self.model.update(f=-np.asarray(d, float)) >= 0:
            _, f, flag, info = self.model.solve()
            if flag == 1:
                return 0, float(-f), np.maximum(np.asarray(info["lam"], float), 0.0)
        st, v, _, mu = solve_lp(self.A, self.b, d)
        return st, v, mu


class PairBox:
    """ymax >= |y| on P = {A y <= b} without an LP, from the opposite rows of A: for rows i, j
    with a_j = -a_i + r_ij (r_ij ~ 0; symmetric bounds give r_ij = 0) the slacks s = b - A y >= 0
    satisfy s_i + s_j = b_i + b_j - r_ij'y, so s_i <= b_i + b_j + |r_ij|_1 |y|_inf. With
    L = pinv(A_S) for the paired rows S, y = L (b_S - s_S) + (I - L A_S) y, hence
    |y_k| <= alpha_k + beta_k |y|_inf as in :func:`box_one_lp`. Doubled for round-off.
    :meth:`make` does the part that depends on A only (None if the pairs do not span);
    :meth:`ymax` the part that depends on b."""

    def __init__(self, S, part, L, absL, E, r1):
        self.S, self.part, self.L, self.absL, self.E, self.r1 = S, part, L, absL, E, r1

    @classmethod
    def make(cls, A: np.ndarray) -> "PairBox | None":
        rows, d = A.shape
        if rows < 2 * d:
            return None
        # rows equal up to 1e-12 after rounding (+ 0.0 turns -0.0 into 0.0 for the byte keys)
        Rp = np.ascontiguousarray(np.round(A, 12) + 0.0)
        Rm = np.ascontiguousarray(np.round(-A, 12) + 0.0)
        key = {Rp[i].tobytes(): i for i in range(rows)}
        part = np.array([key.get(Rm[i].tobytes(), -1) for i in range(rows)])
        S = np.flatnonzero(part >= 0)
        if S.size < d:
            return None
        A_S = A[S]
        try:
            U, sv, Vt = np.linalg.svd(A_S, full_matrices=False)
        except np.linalg.LinAlgError:
            return None
        if not sv[-1] > 1e-10 * sv[0]:
            return None
        L = (Vt.T / sv) @ U.T
        absL = np.abs(L)
        E = np.abs(np.eye(d) - L @ A_S).sum(axis=1) + 1e-12 * (absL @ np.abs(A_S)).sum(axis=1)
        r1 = np.abs(A_S + A[part[S]]).sum(axis=1)
        return cls(S, part[S], L, absL, E, r1)

    def ymax(self, b: np.ndarray) -> np.ndarray | None:
        smax0 = b[self.S] + b[self.part]
        if np.any(smax0 < -1e-9):
            return None               # empty
        alpha = np.abs(self.L @ b[self.S]) + self.absL @ np.maximum(smax0, 0.0)
        beta = self.absL @ self.r1 + self.E
        if not (np.all(np.isfinite(alpha)) and np.max(beta) < 0.5):
            return None
        Y = float(np.max(alpha)) / (1.0 - float(np.max(beta)))
        ymax = 2.0 * (alpha + beta * Y) + 1e-9
        return ymax if np.all(np.isfinite(ymax)) else None


def box_pairs(PA: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """:class:`PairBox` in one call (None if the opposite rows of P do not span)."""
    pb = PairBox.make(PA)
    return None if pb is None else pb.ymax(b)


def dual_bound(A: np.ndarray, b: np.ndarray, d: np.ndarray, mu: np.ndarray, ymax: np.ndarray) -> float:
    """An upper bound on max d'y over {A y <= b}, |y| <= ymax, from multipliers mu >= 0 (an LP's,
    and their least-squares refinement on its support): d'y = mu'A y + (d - A'mu)'y <=
    mu'b + |d - A'mu|'ymax, whatever the LP's accuracy."""
    mu = np.maximum(np.asarray(mu, float), 0.0)
    act = np.flatnonzero(mu > 1e-12 * max(1.0, float(np.max(mu, initial=0.0))))
    if act.size == 0:
        return float(np.abs(d) @ ymax)
    cands = [mu[act]]
    sol, *_ = np.linalg.lstsq(A[act].T, d, rcond=None)
    if np.all(sol >= -1e-14):
        cands.append(np.maximum(sol, 0.0))
    return min(float(w @ b[act] + np.abs(d - A[act].T @ w) @ ymax) for w in cands)


def box_one_lp(PA: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """ymax >= |y| on P = {PA y <= b} from ONE LP (None if that fails or P looks unbounded).

    The LP  min tau  s.t.  PA y <= tau 1,  sum_i (tau - PA_i y) = 1  has, at its optimum,
    multipliers giving w = lambda - nu 1 > 0 with PA'w = eps ~ 0 (P bounded: its rows span
    positively). For y in P the slacks s = b - PA y >= 0 satisfy w's = w'b - eps'y, so
    s_i <= (w'b + |eps|_1 |y|_inf) / w_i, and for any left inverse L (here pinv(PA))
    y = L (b - s) + (I - L PA) y gives |y| <= |L b| + |L| s_max + |I - L PA| |y|: with
    Y = |y|_inf, |y_k| <= alpha_k + beta_k Y, so Y <= max alpha / (1 - max beta) and
    |y_k| <= alpha_k + beta_k Y. Valid whatever the LP's accuracy (w is only a candidate; its
    residual eps enters the bound); the result is doubled for the round-off of these products."""
    rows, d = PA.shape
    s1 = PA.sum(axis=0)
    A = np.ascontiguousarray(np.vstack([np.hstack([PA, -np.ones((rows, 1))]), np.r_[-s1, float(rows)]]))
    bu = np.r_[np.zeros(rows), 1.0]
    bl = np.r_[np.full(rows, -BIG), 1.0]
    try:
        _, _, flag, info = daqp.solve(None, np.r_[np.zeros(d), 1.0], A, bu, bl, primal_tol=1e-10)
    except Exception:          # noqa: BLE001 - any solver trouble: the LP box is used instead
        return None
    if flag != 1:
        return None
    lam = np.asarray(info["lam"], float)
    best = None
    for sgn in (-1.0, 1.0):     # w = lambda -+ nu 1, whichever DAQP's sign convention gives
        w = np.maximum(lam[:rows], 0.0) + sgn * lam[rows]
        if np.min(w) > 0:
            eps = PA.T @ w
            res = float(np.abs(eps).sum())
            if best is None or res < best[1]:
                best = (w, res)
    if best is None:
        return None
    w, eps1 = best
    try:
        L = np.linalg.pinv(PA)
    except np.linalg.LinAlgError:
        return None
    absL = np.abs(L)
    E = np.abs(np.eye(d) - L @ PA).sum(axis=1) + 1e-12 * (absL @ np.abs(PA)).sum(axis=1)
    Lw = absL @ (1.0 / w)
    alpha = np.abs(L @ b) + max(float(w @ b), 0.0) * Lw
    beta = eps1 * Lw + E
    if not (np.all(np.isfinite(alpha)) and np.max(beta) < 0.5):
        return None
    Y = float(np.max(alpha)) / (1.0 - float(np.max(beta)))
    ymax = 2.0 * (alpha + beta * Y) + 1e-9
    return ymax if np.all(np.isfinite(ymax)) else None
