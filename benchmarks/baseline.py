"""Baselines that `make bench` measures our code against, in the same run.

* ``maximal_rci_lp``: the same backward fixed point, the "plain" way: redundancy removal and the
  convergence test with one ``linprog`` per row (what sets-notes.md measured at about 0.5 s).
* ``maximal_rci_old``: the exact method as it was before issue 7 (item 3), kept verbatim in
  behaviour and self-contained (its own Chebyshev LP, qhull reduction and Fourier-Motzkin), so that
  later changes to ``controller_node.core.sets.polytope`` do not speed it up: a Chebyshev LP and a fresh qhull
  call for every new set, the certificate's vertices x rows x rows array, one LP per vertex for
  several inputs, no budget.
* The unpruned condensed QP is ``MPC(..., prune=False)``.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linprog
from scipy.spatial import HalfspaceIntersection, QhullError

from controller_node.core.constraints import ConstraintSet
from controller_node.core.rci.exact import _inflated
from controller_node.core.rci.steps import lift
from controller_node.core.sets.hull import fourier_motzkin
from controller_node.core.sets.polytope import Polytope

__all__ = ["maximal_rci_lp", "maximal_rci_old", "certify_rci_old"]


def _lp_max(A, b, d):
    r = linprog(-d, A_ub=A, b_ub=b, bounds=[(None, None)] * A.shape[1], method="highs")
    return -r.fun if r.status == 0 else (np.inf if r.status == 3 else -np.inf)


def _lp_reduce(A, b):
    keep = np.ones(A.shape[0], bool)
    for i in range(A.shape[0]):
        keep[i] = False
        idx = np.flatnonzero(keep)
        if _lp_max(np.vstack([A[idx], A[i]]), np.r_[b[idx], b[i] + 1.0], A[i]) > b[i] + 1e-9:
            keep[i] = True
    return A[keep], b[keep]


def maximal_rci_lp(cs: ConstraintSet, max_iter: int = 500, tol: float = 1e-9) -> Polytope:
    n = cs.model.n
    W = _inflated(cs.W_x)
    A, b = fourier_motzkin(cs.K.A, cs.K.b, n)
    P = Polytope.from_halfspaces(A, b)
    C = Polytope(*_lp_reduce(P.A, P.b))
    for _ in range(max_iter):
        A_l, b_l = lift(cs, C, W)
        A, b = fourier_motzkin(*(lambda P: (P.A, P.b))(Polytope.from_halfspaces(A_l, b_l)), n)
        P = Polytope.from_halfspaces(np.vstack([A, C.A]), np.r_[b, C.b])
        Cn = Polytope(*_lp_reduce(P.A, P.b))
        gap = max(_lp_max(C.A, C.b, a) - bi for a, bi in zip(Cn.A, Cn.b))
        C = Cn
        if gap <= tol:
            return C
    raise RuntimeError("baseline did not converge")


# --- the exact method before issue 7, item 3 ----------------------------------------------------
# Sets are plain (A, b) pairs with unit rows; every "new set" pays what the old Polytope paid: a
# Chebyshev LP (is_empty / the qhull centre) and a qhull call (vertices, support functions).

_EMPTY_TOL, _ZERO_TOL = 1e-9, 1e-12


def _normalise(A, b):
    P = Polytope.from_halfspaces(A, b)  # normalisation and duplicate removal (unchanged code)
    return np.array(P.A), np.array(P.b)


def _old_fm(A, b, j):
    """The old Fourier-Motzkin: builds all pairs, no budget."""
    a = A[:, j]
    pos, neg = a > _ZERO_TOL, a < -_ZERO_TOL
    zer = ~(pos | neg)
    rest = np.delete(A, j, axis=1)
    Ap, bp = rest[pos] / a[pos, None], b[pos] / a[pos]
    An, bn = rest[neg] / -a[neg, None], b[neg] / -a[neg]
    comb_A = (Ap[:, None, :] + An[None, :, :]).reshape(-1, rest.shape[1])
    comb_b = (bp[:, None] + bn[None, :]).ravel()
    return np.vstack([rest[zer], comb_A]), np.concatenate([b[zer], comb_b])


def _old_cheb(A, b):
    n = A.shape[1]
    for method in ("highs", "highs-ds", "highs-ipm"):
        res = linprog(np.r_[np.zeros(n), -1.0], A_ub=np.hstack([A, np.ones((A.shape[0], 1))]), b_ub=b,
                      bounds=[(None, None)] * n + [(None, 1e9)], method=method)
        if res.status == 2:
            return np.zeros(n), -np.inf
        if res.status == 0:
            return res.x[:n], float(res.x[n])
    raise RuntimeError(f"Chebyshev LP failed: {res.message}")


def _old_qhull(A, b, c):
    """(kept A, kept b, vertices, bounded) or None where qhull cannot run."""
    n = A.shape[1]
    if n < 2 or A.shape[0] <= n:
        return None
    try:
        with np.errstate(divide="ignore", invalid="ignore"):
            hs = HalfspaceIntersection(np.hstack([A, -b[:, None]]), c)
    except (QhullError, ValueError):
        return None
    keep = np.unique(np.concatenate([np.asarray(f) for f in hs.dual_facets]))
    bounded = bool(np.all(hs.dual_equations[:, -1] < 0))
    return A[keep].copy(), b[keep].copy(), (hs.intersections if bounded else np.zeros((0, n))), bounded


def _old_reduce(A, b, hint=None):
    """Polytope.reduce as it was: the hint if its slack is > 1e-7, else Chebyshev LP, then qhull
    (LP-per-row where qhull cannot run). Returns (A, b, empty)."""
    if hint is not None and A.shape[0] and np.min(b - A @ hint) > 1e-7:
        r = _old_qhull(A, b, hint)
        if r is not None:
            return r[0], r[1], False
    c, rad = _old_cheb(A, b)
    if rad <= _EMPTY_TOL:
        return A, b, True
    r = _old_qhull(A, b, c)
    if r is not None:
        return r[0], r[1], False
    A, b = _lp_reduce(A, b)
    return A, b, False


def _old_vertices(A, b):
    """What C.vertices() / C.support() cost on a new set: a Chebyshev LP and a qhull call."""
    c, _ = _old_cheb(A, b)
    r = _old_qhull(A, b, c)
    if r is None or not r[3]:
        raise RuntimeError("old vertices: unbounded or degenerate set")
    return r[2]


def _old_project_inputs(A, b, n, hint):
    A, b = _normalise(A, b)
    for _ in range(A.shape[1] - n):
        A, b = _normalise(*_old_fm(A, b, A.shape[1] - 1))
        A, b, _ = _old_reduce(A, b, hint if A.shape[1] == n else None)
    return A, b


def maximal_rci_old(cs: ConstraintSet, max_iter: int = 500, conv_tol: float = 1e-9):
    """The exact maximal RCI set as computed before issue 7 (item 3): returns (A, b, margin), or
    None when the set is empty. Raises RuntimeError where the old code would have failed."""
    n = cs.model.n
    W_it = _inflated(cs.W_x)
    A, b = _old_project_inputs(cs.K.A, cs.K.b, n, None)
    hint, r_hint = _old_cheb(A, b)
    if r_hint <= _EMPTY_TOL:
        return None
    r = _old_qhull(A, b, hint)              # C_0.is_bounded(), cached for C_0's support below
    V = r[2] if r is not None and r[3] else None
    for _ in range(max_iter):
        C = Polytope(A, b)
        A_l, b_l = lift(cs, C, W_it)
        pA, pb = _old_project_inputs(A_l, b_l, n, hint)
        sA, sb = _normalise(np.vstack([pA, A]), np.concatenate([pb, b]))
        if np.min(sb - sA @ hint) < 0.05 * r_hint:
            hint, r_hint = _old_cheb(sA, sb)
            if r_hint <= _EMPTY_TOL:
                return None
        nA, nb, _ = _old_reduce(sA, sb, hint)
        V = _old_vertices(A, b) if V is None else V
        gap = float(np.max(np.max(nA @ V.T, axis=1) - nb))
        A, b, V = nA, nb, None
        if gap <= conv_tol:
            break
    return A, b, certify_rci_old(cs, Polytope(A, b))


def certify_rci_old(cs: ConstraintSet, C: Polytope) -> float:
    """The old certificate: a (vertices, rows, rows) array for scalar Delta u, else one LP per vertex."""
    A_l, b_l = lift(cs, C, cs.W_x)
    n = cs.model.n
    V = _old_vertices(C.A, C.b)
    Gx, Gu = A_l[:, :n], A_l[:, n:]
    beta = b_l[None, :] - V @ Gx.T
    if Gu.shape[1] == 1:
        alpha = Gu[:, 0]
        pos, neg, zer = alpha > 1e-14, alpha < -1e-14, np.abs(alpha) <= 1e-14
        bp, ap = beta[:, pos], alpha[pos]
        bn, an = beta[:, neg], alpha[neg]
        h = (bp[:, :, None] * (-an)[None, None, :] + bn[:, None, :] * ap[None, :, None]) / (
            ap[None, :, None] - an[None, None, :])
        worst = h.reshape(V.shape[0], -1).min(axis=1)
        if np.any(zer):
            worst = np.minimum(worst, beta[:, zer].min(axis=1))
        return float(worst.min())
    m = Gu.shape[1]
    worst = np.inf
    for v in range(V.shape[0]):
        res = linprog(np.r_[np.zeros(m), -1.0], A_ub=np.hstack([Gu, np.ones((Gu.shape[0], 1))]),
                      b_ub=beta[v], bounds=[(None, None)] * m + [(None, 1.0)], method="highs")
        if res.status != 0:
            return -np.inf
        worst = min(worst, float(res.x[-1]))
    return worst
