"""The certificate of a tube set: is the lifted set robustly invariant under its own policy for the
declared W? Checked by LPs and multiplier bounds, with nothing of the construction but the policy
(:func:`certify_implicit`); rigorous up to floating point whatever the LP solver's accuracy.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog, nnls

from ..constraints import ConstraintSet
from ..sets.base import PolytopeError, UnboundedError
from ..sets.lifted import LiftedSet
from ..sets.lp import WarmLP, box_one_lp, box_pairs, solve_lp
from .result import CERT_TOL, RCIBudget
from .tube_sets import Clock

__all__ = ["Certificate", "certify_implicit", "CERT_WINDOW", "MATCH_TOL"]

#: window half-width (steps) of the certificate's small LPs (see certify_implicit)
CERT_WINDOW = 10
#: a required row matched to a row of the set that is short by at most this needs no LP
MATCH_TOL = 1e-3 * CERT_TOL
#: at most this many rows still short after the LPs get HiGHS's multipliers before any box LP
SHARP_ROWS = 50
#: non-negative least squares on a degenerate support of at most this many rows
NNLS_MAX = 400


def _highs_multipliers(PA: np.ndarray, b: np.ndarray, d: np.ndarray) -> np.ndarray | None:
    """The multipliers mu >= 0 of max d'y over {PA y <= b} from HiGHS (None if it has no optimum)."""
    res = linprog(-d, A_ub=PA, b_ub=b, bounds=[(None, None)] * PA.shape[1], method="highs")
    if res.status != 0:
        return None
    return np.maximum(-np.asarray(res.ineqlin.marginals, float), 0.0)


@dataclass(frozen=True)
class Certificate:
    """Worst slack of the robust invariance conditions (``margin``), where it is attained, and
    the work done: LPs solved, required rows matched to a row of the set, wall time."""

    margin: float
    worst: str
    lps: int
    matched: int
    rows: int
    seconds: float


def _coordinate_bound(warm: WarmLP, k: int, clock: Clock) -> float:
    """A bound on |y_k| over P from the two LPs along +-e_k (doubled, for the LPs' accuracy)."""
    e = np.zeros(warm.A.shape[1])
    e[k] = 1.0
    vals = []
    for sgn in (1.0, -1.0):
        st, v, _ = warm.max(sgn * e)
        if st == 2:
            raise PolytopeError("support of an empty set")
        if st == 3:
            raise UnboundedError("the lifted set is unbounded in a direction that must be bounded")
        vals.append(abs(v))
        clock.check_time("certificate (bounding box)")
    return 2.0 * max(vals) + 1e-9


def _box_lps(PA: np.ndarray, b: np.ndarray, clock: Clock) -> np.ndarray:
    """ymax >= |y| on P from 2 dim(y) LPs (the bounding box, doubled), on one warm DAQP workspace
    (any value but an optimum is re-solved cold: WarmLP)."""
    warm = WarmLP(PA, b)
    return np.array([_coordinate_bound(warm, k, clock) for k in range(PA.shape[1])])


def certify_implicit(cs: ConstraintSet, C: LiftedSet, budget: RCIBudget | None = None, *,
                     _clock: Clock | None = None) -> Certificate:
    """Robust invariance of the lifted set P = {(x, z) : A_x x + A_z z <= b} under its policy,
    checked by LPs and nothing of the construction but the policy (gain F, N_t, c_tail):

        Delta u = F x + c_0,   z' = (c_1, .., c_{N_t-1}, c_tail) + w_gain w,

    for every (x, z) in P: (x, Delta u) in K, and (A x + B Delta u + B_w w, z') in P for every w
    in the declared W_x (support function of the box). Each required row d'(x, z) <= beta is
    bounded by a multiplier mu >= 0 of P's rows: d'y = mu'A y + (d - A'mu)'y <= mu'b +
    |d - A'mu|'|y|_max. |y|_max comes from P's opposite rows without an LP (:class:`~..sets.lp.PairBox`)
    or from one LP (:func:`~..sets.lp.box_one_lp`), and, when neither works or the margin comes out short,
    from P's bounding box (2 dim LPs). A required row that is a row of P (up to 1e-9 in
    direction) gets mu = its scale at that row, without an LP. The others get the multipliers of
    an LP over a window first: the rows of P that are functions of (s_a, c_a, .., c_e) alone
    (s_a the nominal prediction of the policy, from the model and F only; found by projecting P's
    rows on that subspace), a relaxation of P in those coordinates with a = e_d - CERT_WINDOW,
    e = e_d + CERT_WINDOW around the last step e_d the row involves; then, if that bound is
    short, of the LP over all of P. Multipliers are re-solved by least squares on their support
    when that is sharper. The bound is rigorous up to floating point regardless of the LP
    solver's tolerances or of how the multipliers were found. Returns the worst slack beta -
    bound as ``margin``: >= -CERT_TOL iff certified. The clock is checked after every LP
    (BudgetExceeded)."""
    t0 = time.perf_counter()
    if C.policy is None:
        raise ValueError("certify_implicit needs the set's policy (a LiftedSet from the tube construction)")
    clock = _clock if _clock is not None else Clock(RCIBudget() if budget is None else budget)
    pol = C.policy
    mdl = cs.model
    n, m, N = mdl.n, mdl.m, pol.horizon
    nz = C.n_lifted
    if C.dim != n or nz != N * m or pol.gain.shape != (m, n):
        raise ValueError(f"set and policy do not match the model: dim {C.dim} (n = {n}), "
                         f"{nz} lifted (N_t m = {N * m}), gain {pol.gain.shape}")
    if C.is_empty():
        return Certificate(-np.inf, "empty set", 0, 0, 0, time.perf_counter() - t0)
    F = pol.gain
    A, B, Bw = mdl.A, mdl.B, mdl.B_w
    Phi = A + B @ F
    E0 = np.zeros((m, nz))
    E0[:, :m] = np.eye(m)
    S = np.zeros((nz, nz))                       # z -> (c_1 .. c_{N-1}, 0)
    S[: nz - m, m:] = np.eye(nz - m)
    tail = np.zeros(nz)
    tail[nz - m:] = pol.c_tail
    Ax, Az, b = C.lifted()
    G, H, g = cs.K.A[:, :n], cs.K.A[:, n:], cs.K.b
    # required rows d'(x, z) <= beta
    D_K = np.hstack([G + H @ F, H @ E0])
    beta_K = g.copy()
    D_P = np.hstack([Ax @ Phi, Ax @ B @ E0 + Az @ S])
    if pol.w_gain is None:
        beta_P = b - Az @ tail - cs.W_x.linear_image_support(Ax, Bw)
    else:
        if pol.w_gain.shape != (nz, Bw.shape[1]):
            raise ValueError(f"the policy's w_gain has shape {pol.w_gain.shape}, want {(nz, Bw.shape[1])}")
        # z' = S z + tail + w_gain w: the successor's rows see w through B_w and through z'
        beta_P = b - Az @ tail - cs.W_x.linear_image_support(np.hstack([Ax, Az]), np.vstack([Bw, pol.w_gain]))
    D = np.vstack([D_K, D_P])
    beta = np.r_[beta_K, beta_P]
    labels = [f"K row {i}" for i in range(D_K.shape[0])] + [f"successor of lifted row {i}" for i in range(D_P.shape[0])]
    clock.check_rows(D.shape[0], D.shape[1], "the certificate's required rows")
    PA = C._A
    lps = 2                                       # the Chebyshev LP of is_empty and _box_one_lp
    ymax = box_pairs(PA, b)
    if ymax is None:
        ymax = box_one_lp(PA, b)
    exact_box = ymax is None
    if exact_box:
        ymax = _box_lps(PA, b, clock)
        lps += 2 * (n + nz)
    clock.check_time("certificate")
    scale = np.linalg.norm(D, axis=1)
    Dn = D / np.where(scale > 0, scale, 1.0)[:, None]
    # the multipliers of every row: (index of P's row, its scale) for matched rows, else vectors
    match_j = np.full(D.shape[0], -1)
    mus: dict[int, list[np.ndarray]] = {}
    chunk = max(1, int(2e6 // max(1, PA.shape[0])))      # <= 16 MB of dot products at a time
    for s in range(0, D.shape[0], chunk):
        dots = Dn[s:s + chunk] @ PA.T
        j = np.argmax(dots, axis=1)
        ok = dots[np.arange(len(j)), j] > 1.0 - 1e-9
        match_j[s + np.flatnonzero(ok)] = j[ok]
        clock.check_time("certificate (matching rows)")

    def bounds(ymax: np.ndarray) -> np.ndarray:
        out = np.full(D.shape[0], np.inf)
        mi = np.flatnonzero(match_j >= 0)
        if mi.size:
            jj = match_j[mi]
            res = D[mi] - scale[mi, None] * PA[jj]
            out[mi] = scale[mi] * b[jj] + np.abs(res) @ ymax
        out[scale == 0] = 0.0
        for i, cand in mus.items():
            for mu in cand:
                out[i] = min(out[i], mu @ b + np.abs(D[i] - PA.T @ mu) @ ymax)
        return out

    bound = bounds(ymax)
    # a matched row short by less than this does not need an LP (the margin still reports it)
    matched = bound <= beta + MATCH_TOL
    n_matched = int(np.count_nonzero(matched & (match_j >= 0)))
    todo = np.flatnonzero(~matched & (scale > 0))
    # windows: the rows of P that are functions of (s_a, c_a .. c_e) alone (the nominal
    # prediction of the policy, from the model and F only), as a relaxation in those coordinates
    Phi_pow = [np.eye(n)]
    for _ in range(N):
        Phi_pow.append(Phi @ Phi_pow[-1])
    windows: dict[tuple[int, int], tuple] = {}

    def window(a: int, e: int):
        if (a, e) not in windows:
            L = e - a + 1
            W = np.zeros((n + L * m, n + nz))
            W[:n, :n] = Phi_pow[a]
            for l in range(a):
                W[:n, n + l * m:n + (l + 1) * m] = Phi_pow[a - 1 - l] @ B
            W[n:, n + a * m:n + (e + 1) * m] = np.eye(L * m)
            U, _ = np.linalg.qr(W.T)                 # orthonormal basis of W's row space
            R_ = PA @ U
            expr = np.flatnonzero(np.linalg.norm(PA - R_ @ U.T, axis=1) <= 1e-10)
            windows[(a, e)] = (U, expr, np.ascontiguousarray(R_[expr]))
        return windows[(a, e)]

    def candidates(mu: np.ndarray, d: np.ndarray, rows_: np.ndarray) -> list[np.ndarray]:
        """mu (on rows_ of P) and its least-squares refinement on its support, as P-vectors."""
        full = np.zeros(PA.shape[0])
        full[rows_] = mu
        out = [full]
        act = rows_[mu > 1e-12 * max(1.0, float(np.max(mu, initial=0.0)))]
        if act.size:
            sol, *_ = np.linalg.lstsq(PA[act].T, d, rcond=None)
            if np.all(sol >= -1e-14):
                mu2 = np.zeros(PA.shape[0])
                mu2[act] = np.maximum(sol, 0.0)
                out.append(mu2)
            elif act.size <= NNLS_MAX:
                # degenerate support: the non-negative least-squares multipliers on it
                sol, _ = nnls(PA[act].T, d, maxiter=50 * act.size)
                mu2 = np.zeros(PA.shape[0])
                mu2[act] = sol
                out.append(mu2)
        return out

    def best(i: int, cand: list[np.ndarray]) -> float:
        return min((mu @ b + np.abs(D[i] - PA.T @ mu) @ ymax for mu in cand), default=np.inf)

    for i in todo:
        zi = np.flatnonzero(D[i, n:])
        e_d = int(zi[-1]) // m if zi.size else 0
        a, e = max(0, e_d - CERT_WINDOW), min(N - 1, e_d + CERT_WINDOW)
        cand: list[np.ndarray] = []
        if (a, e) != (0, N - 1):
            U, expr, R_ = window(a, e)
            dd = U.T @ D[i]
            if expr.size and np.linalg.norm(D[i] - U @ dd) <= 1e-10 * scale[i]:
                st, v, y, mu = solve_lp(R_, b[expr], dd)
                lps += 1
                if st == 0:
                    cand = candidates(mu, D[i], expr)
                clock.check_time("certificate")
        if best(int(i), cand) > beta[i] + MATCH_TOL:
            st, v, y, mu = solve_lp(PA, b, D[i])
            lps += 1
            if st == 0:
                cand += candidates(mu, D[i], np.arange(PA.shape[0]))
            clock.check_time("certificate")
        mus[int(i)] = cand
    bound = bounds(ymax)
    short = np.flatnonzero(beta - bound < -CERT_TOL)
    if short.size and short.size <= SHARP_ROWS:
        # few rows short: sharper multipliers first (HiGHS's duals, and non-negative least squares
        # on their support), which costs one LP per row instead of a box LP per coordinate
        for i in short:
            mu = _highs_multipliers(PA, b, D[i])
            lps += 1
            if mu is not None:
                mus.setdefault(int(i), []).extend(candidates(mu, D[i], np.arange(PA.shape[0])))
            clock.check_time("certificate")
        bound = bounds(ymax)
    if not exact_box and np.min(beta - bound) < -CERT_TOL:
        # the box without LPs may be loose: the bounding box by LPs before any verdict, but only
        # along the coordinates that weigh in the short rows' bounds, the heaviest first
        # (|d - A'mu|_k ymax_k); each LP bound replaces a looser valid one, so the bound stays valid
        # (issue 19: a 10-state column, 264 box LPs of 50 ms each for the whole box)
        done = np.zeros(PA.shape[1], bool)
        warm = WarmLP(PA, b)
        while True:
            short = np.flatnonzero(beta - bound < -CERT_TOL)
            if not short.size or done.all():
                break
            weight = np.zeros(PA.shape[1])
            for i in short:
                j = match_j[i]
                res = [np.abs(D[i] - PA.T @ mu) for mu in mus.get(int(i), [])]
                if j >= 0:
                    res.append(np.abs(D[i] - scale[i] * PA[j]))
                if res:
                    weight = np.maximum(weight, np.min(res, axis=0) * ymax)
            weight[done] = -1.0
            order = np.argsort(-weight)
            batch = order[: max(1, min(16, int(np.count_nonzero(weight > 0))))]
            if weight[batch[0]] <= 0:
                batch = np.flatnonzero(~done)
            for k in batch:
                ymax[k] = min(ymax[k], _coordinate_bound(warm, int(k), clock))
                lps += 2
                done[k] = True
            bound = bounds(ymax)
    slack = beta - bound
    w = int(np.argmin(slack))
    return Certificate(float(slack[w]), labels[w], lps, n_matched, D.shape[0], time.perf_counter() - t0)
