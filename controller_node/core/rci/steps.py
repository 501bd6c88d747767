"""The one-step sets of (17) that every RCI computation, certificate and MPC builds on.

With K the constraint set of (17) over (x, Delta u) and S a set of states,

    L(S) = {(x, Delta u) in K : A x + B Delta u in S ~ B_w o W_x}         (the lifted one-step set)

so that Pre(S) = proj_x L(S) and, for S = C, the robust admissible inputs
C_Delta_u(x) = {Delta u : (x, Delta u) in L(C)} of (18d).
"""

from __future__ import annotations

import numpy as np

from ..constraints import ConstraintSet
from ..sets import hull
from ..sets.base import ABS_TOL, HINT_MIN_SLACK, NO_LIMITS, WorkLimits
from ..sets.polytope import Box, Polytope, eliminate

__all__ = ["lift", "step_set", "step_set_tagged", "successor_pairs", "project_inputs", "admissible_inputs",
           "input_interval"]


def lift(cs: ConstraintSet, S: Polytope, W_x: Box) -> tuple[np.ndarray, np.ndarray]:
    """Rows of {(x, Delta u) in K : A x + B Delta u in S ~ B_w o W_x}."""
    mdl = cs.model
    F, f = S.A, S.b
    succ_A = np.hstack([F @ mdl.A, F @ mdl.B])
    succ_b = f - W_x.linear_image_support(F, mdl.B_w)
    return np.vstack([cs.K.A, succ_A]), np.concatenate([cs.K.b, succ_b])


def step_set(cs: ConstraintSet, C: Polytope, W_x: Box) -> Polytope:
    """L_i = {(x, Delta u) in K : x in C, A x + B Delta u in C ~ B_w o W_x}: proj_x L_i = C n Pre(C)."""
    return step_set_tagged(cs, C, W_x)[0]


def step_set_tagged(cs: ConstraintSet, C: Polytope, W_x: Box) -> tuple[Polytope, np.ndarray]:
    """:func:`step_set` and, for each of its rows, the row p of C whose successor row
    F_p (A x + B Delta u) <= f_p - h_p it is, or -1 (a row of K or of C itself, or a successor row
    merged with one of those)."""
    A_l, b_l = lift(cs, C, W_x)
    A_c = np.hstack([C.A, np.zeros((C.n_rows, cs.model.m))])
    nK = cs.K.n_rows
    L, src = Polytope.from_halfspaces_tracked(np.vstack([A_l, A_c]), np.concatenate([b_l, C.b]))
    tag_in = np.full(src.size, -1)
    tag_in[nK:nK + C.n_rows] = np.arange(C.n_rows)
    kept = src >= 0
    lo, hi = np.full(L.n_rows, C.n_rows), np.full(L.n_rows, -1)
    np.minimum.at(lo, src[kept], tag_in[kept])
    np.maximum.at(hi, src[kept], tag_in[kept])
    return L, np.where(lo == hi, hi, -1)   # a row keeps a tag only if every row merged into it has it


def successor_pairs(cs: ConstraintSet, C: Polytope, W_x: Box, L: Polytope, tags: np.ndarray,
                    z: np.ndarray, limits: WorkLimits = NO_LIMITS) -> tuple[np.ndarray, np.ndarray] | None:
    """The row pairs of L = :func:`step_set_tagged` worth combining when Fourier-Motzkin eliminates
    its last input coordinate (:func:`..sets.hull.adjacent_pairs`), without L's vertices.

    The successor rows of L are the facets of S = C ~ B_w o W_x pulled back by the surjective map
    (x, Delta u) -> A x + B Delta u, so two of them meet in a ridge of L only if their facets of S
    meet in a ridge of S, which has at least n - 1 vertices of S: S's vertices (one qhull call in
    R^n, from the successor of L's interior point z) give the incidence. Rows of K and of C pair
    with every row. None where S's vertices cannot be had or the map is not onto (then every pair
    is combined)."""
    mdl = cs.model
    n = mdl.n
    if np.linalg.matrix_rank(np.hstack([mdl.A, mdl.B])) < n:
        return None
    F, f = C.A, C.b - W_x.linear_image_support(C.A, mdl.B_w)
    s0 = mdl.A @ z[:n] + mdl.B @ z[n:]
    slack = float(np.min(f - F @ s0))
    if not slack > HINT_MIN_SLACK:
        return None
    red = hull.qhull_reduce(F, f, (s0, slack), limits)
    if red is None or not red.bounded or red.V.shape[0] == 0:
        return None
    T_S = hull.incidence(F, f, red.V, limits)
    # the rows of free ones (tag -1) are never read
    return hull.adjacent_pairs(L.A, L.dim - 1, T_S[np.maximum(tags, 0)], n - 1, free=tags < 0, limits=limits)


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
