"""The certificate of the maximal RCI set: is C robustly invariant for the declared W?

For every vertex x_v of C, t_v = max over Delta u of the smallest slack of (x_v, Delta u) in K and
A x_v + B Delta u + B_w w in C for all w in W_x (Section III-B, Definition 1). By convexity the
vertices suffice; the margin min_v t_v is reported with every set, and
:func:`controller_node.core.rci.exact.maximal_rci` never returns a set whose margin is below
``-CERT_TOL``. Every t_v is the slack of an explicit witness Delta u, so LP tolerances can only
make the margin smaller, never larger.
"""

from __future__ import annotations

import daqp
import numpy as np
from scipy import sparse
from scipy.optimize import linprog

from ..constraints import ConstraintSet
from ..sets.base import NO_LIMITS, WorkLimits
from ..sets.polytope import Polytope
from .result import CERT_TOL
from ..sets.hull import max_min_scalar
from .steps import lift

__all__ = ["certify_rci", "CERT_BLOCK_ROWS"]

#: Rows per block LP of the certificate for several inputs (vertices are batched up to this).
CERT_BLOCK_ROWS = 50_000
#: HiGHS tolerances of the certificate's LPs (its defaults, 1e-7, are above the margins at stake).
_LP_TIGHT = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}


def certify_rci(cs: ConstraintSet, C: Polytope, limits: WorkLimits = NO_LIMITS) -> float:
    """Worst robust invariance slack of C for the declared W of ``cs``.

    For every vertex x_v of C it computes t_v = max over Delta u of the smallest slack of
    (x_v, Delta u) in K and A x_v + B Delta u + B_w w in C for all w in W_x (support function of
    the box). The result min_v t_v is >= 0 iff C is RCI (convexity: vertices suffice). Every t_v
    is the slack of an explicit witness Delta u, so round-off can only make the margin smaller.

    Scalar Delta u: t_v is the maximum of a concave piecewise-linear function of Delta u, found
    exactly by intersecting the active lines at the ends of a bracket (with a bisection step every
    fourth step), vectorised over vertices in chunks: memory O(chunk x rows), never
    vertices x rows x rows. Several inputs: one small LP per vertex on one DAQP workspace (70 times
    faster than HiGHS here: 0.06 s against 4 s at 2,424 vertices), its witness polished on the
    active rows; vertices whose slack stays below ``-CERT_TOL / 2`` (or where DAQP fails) get the
    block-separable HiGHS LP as well (up to ``CERT_BLOCK_ROWS`` rows; the sum of the t_v is
    maximal iff each is), and keep the better of the two witnesses.
    """
    n = cs.model.n
    V = C.vertices()
    if V.shape[0] == 0:
        return -np.inf
    A_l, b_l = lift(cs, C, cs.W_x)
    Gx, Gu = A_l[:, :n], A_l[:, n:]
    step = limits.chunk(8 * A_l.shape[0] * 8) if Gu.shape[1] == 1 else max(1, CERT_BLOCK_ROWS // A_l.shape[0])
    worst = np.inf
    for s0 in range(0, V.shape[0], step):
        limits.check_time(f"certificate at vertices {s0}..{min(s0 + step, V.shape[0])} of {V.shape[0]}")
        beta = b_l[None, :] - V[s0:s0 + step] @ Gx.T   # (vertices, rows): slack = beta - Gu du
        if Gu.shape[1] == 1:
            t, _ = max_min_scalar(beta, Gu[:, 0])
        else:
            t = _max_min_daqp(beta, Gu)
            weak = np.flatnonzero(~(t >= -CERT_TOL / 2))
            for w0 in range(0, weak.size, step):
                limits.check_time(f"certificate LPs at {weak.size} vertices")
                idx = weak[w0:w0 + step]
                t[idx] = np.fmax(t[idx], _max_min_lp(beta[idx], Gu))
        worst = min(worst, float(t.min()))
    return worst


def _max_min_daqp(beta: np.ndarray, Gu: np.ndarray) -> np.ndarray:
    """t_v = max_du min_r (beta_vr - (Gu du)_r) for each row v of beta: one LP per vertex in the
    variables (du, t) on one DAQP workspace (only the right-hand side changes), each witness
    polished on its active rows (:func:`_polish`). -inf where DAQP gives no optimum."""
    nv, m = beta.shape[0], Gu.shape[1]
    blk = np.ascontiguousarray(np.hstack([Gu, np.ones((Gu.shape[0], 1))]))
    c = np.r_[np.zeros(m), -1.0]
    lo = np.full(blk.shape[0], -1e30)
    X = np.full((nv, m + 1), np.nan)
    mdl = daqp.Model()
    mdl.settings = {"eps_prox": 1e-2}
    if mdl.setup(np.zeros((m + 1, m + 1)), c.copy(), blk.copy(), np.ascontiguousarray(beta[0]), lo.copy())[0] < 0:
        return np.full(nv, -np.inf)
    mdl.settings = {"primal_tol": 1e-10, "eps_prox": 1e-2}
    for v in range(nv):
        if mdl.update(bupper=np.ascontiguousarray(beta[v])) < 0:
            continue
        x, _, flag, _ = mdl.solve()
        if flag == 1:
            X[v] = x
    return _polish(beta, Gu, blk, X)


def _polish(beta: np.ndarray, Gu: np.ndarray, blk: np.ndarray, X: np.ndarray) -> np.ndarray:
    """The slack min_r (beta_vr - Gu du_v) at each witness du_v of X (rows (du, t); NaN: none), or,
    if better, at du_v polished on the LP's active rows (a least-squares solve), so that the LP's
    tolerances cannot overstate it: -inf where there is no witness."""
    m = Gu.shape[1]
    t = np.min(beta - X[:, :m] @ Gu.T, axis=1)
    for v in np.flatnonzero(np.isfinite(t)):
        active = beta[v] - blk @ X[v] <= 1e-8
        if active.sum() >= m + 1:
            sol = np.linalg.lstsq(blk[active], beta[v, active], rcond=None)[0]
            t[v] = max(t[v], float(np.min(beta[v] - Gu @ sol[:m])))
    return np.where(np.isfinite(t), t, -np.inf)


def _max_min_lp(beta: np.ndarray, Gu: np.ndarray) -> np.ndarray:
    """t_v = max_du min_r (beta_vr - (Gu du)_r) for each row v of beta: one block-separable LP
    (variables (du_v, t_v) per vertex, maximise sum t_v), dual simplex with tight tolerances.
    Each t_v is then the slack at an explicit witness: the LP's du_v or, if better, du_v polished
    on the LP's active rows (a least-squares solve), so the LP's tolerances cannot overstate it.
    Falls back to one LP per vertex; -inf where no LP succeeds."""
    nv, m = beta.shape[0], Gu.shape[1]
    blk = np.hstack([Gu, np.ones((Gu.shape[0], 1))])
    res = linprog(np.tile(np.r_[np.zeros(m), -1.0], nv), A_ub=sparse.block_diag([sparse.csr_matrix(blk)] * nv),
                  b_ub=beta.ravel(), bounds=[(None, None)], method="highs-ds", options=_LP_TIGHT)
    if res.status == 0:
        X = res.x.reshape(nv, m + 1)
    else:
        X = np.zeros((nv, m + 1))
        for v in range(nv):
            r = linprog(np.r_[np.zeros(m), -1.0], A_ub=blk, b_ub=beta[v], bounds=[(None, None)],
                        method="highs-ds", options=_LP_TIGHT)
            if r.status != 0:
                X[v] = np.nan
            else:
                X[v] = r.x
    return _polish(beta, Gu, blk, X)
