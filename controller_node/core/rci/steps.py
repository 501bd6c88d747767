"""The one-step sets of (17) that every RCI computation, certificate and MPC builds on.

With K the constraint set of (17) over (x, Delta u) and S a set of states,

    L(S) = {(x, Delta u) in K : A x + B Delta u in S ~ B_w o W_x}         (the lifted one-step set)

so that Pre(S) = proj_x L(S) and, for S = C, the robust admissible inputs
C_Delta_u(x) = {Delta u : (x, Delta u) in L(C)} of (18d).
"""

from __future__ import annotations

import numpy as np

from ..constraints import ConstraintSet
from ..sets.base import ABS_TOL, NO_LIMITS, WorkLimits
from ..sets.polytope import Box, Polytope, eliminate

__all__ = ["lift", "step_set", "project_inputs", "admissible_inputs", "input_interval", "max_min_scalar"]


def lift(cs: ConstraintSet, S: Polytope, W_x: Box) -> tuple[np.ndarray, np.ndarray]:
    """Rows of {(x, Delta u) in K : A x + B Delta u in S ~ B_w o W_x}."""
    mdl = cs.model
    F, f = S.A, S.b
    succ_A = np.hstack([F @ mdl.A, F @ mdl.B])
    succ_b = f - W_x.linear_image_support(F, mdl.B_w)
    return np.vstack([cs.K.A, succ_A]), np.concatenate([cs.K.b, succ_b])


def step_set(cs: ConstraintSet, C: Polytope, W_x: Box) -> Polytope:
    """L_i = {(x, Delta u) in K : x in C, A x + B Delta u in C ~ B_w o W_x}: proj_x L_i = C n Pre(C)."""
    A_l, b_l = lift(cs, C, W_x)
    A_c = np.hstack([C.A, np.zeros((C.n_rows, cs.model.m))])
    return Polytope.from_halfspaces(np.vstack([A_l, A_c]), np.concatenate([b_l, C.b]))


def project_inputs(A: np.ndarray, b: np.ndarray, n: int, hint: np.ndarray | None,
                    limits: WorkLimits = NO_LIMITS) -> Polytope:
    """Eliminate the m input columns after the first n (Fourier-Motzkin, reduce after each);
    ``hint`` is a strictly interior point of the lifted set (or None: Chebyshev LPs)."""
    P = Polytope.from_halfspaces(A, b)
    if hint is None:
        if P.is_empty():
            return Polytope.empty(n)
        hint = P.interior_point()[0]
    return eliminate(P, n, interior_hint=hint, limits=limits)


def admissible_inputs(cs: ConstraintSet, C: Polytope) -> Polytope:
    """The robust admissible input set C_Delta_u as the lifted polytope in (x, Delta u):
    C_Delta_u(x) = {Delta u : (x, Delta u) in K, A x + B Delta u in C ~ B_w o W_x}."""
    A_l, b_l = lift(cs, C, cs.W_x)
    return Polytope.from_halfspaces(A_l, b_l).reduce()


def input_interval(L: Polytope, x: np.ndarray, n: int) -> tuple[float, float]:
    """For scalar Delta u, the closed-form interval C_Delta_u(x) = [lo, hi] (lo > hi: empty)."""
    Gx, gu = L.A[:, :n], L.A[:, n]
    r = L.b - Gx @ np.asarray(x, float)
    up = gu > 1e-14
    dn = gu < -1e-14
    hi = np.min(r[up] / gu[up]) if np.any(up) else np.inf
    lo = np.max(r[dn] / gu[dn]) if np.any(dn) else -np.inf
    if np.any(~(up | dn) & (r < -ABS_TOL)):
        return 1.0, -1.0
    return float(lo), float(hi)


def max_min_scalar(beta: np.ndarray, alpha: np.ndarray, max_steps: int = 200
                    ) -> tuple[np.ndarray, np.ndarray]:
    """t_v = max_d min_r (beta_vr - alpha_r d) for each row v of beta (scalar d), and the witness d_v.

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
        act = act[upper[act] - best[act] > 1e-13 * np.maximum(1.0, np.abs(upper[act]))]
        if act.size == 0:
            break
    return np.minimum(best, const), arg
