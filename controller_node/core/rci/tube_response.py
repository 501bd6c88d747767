"""The tube's disturbance response chosen by one LP, where no fixed gain has room (issue 19).

A fixed-gain tube answers a disturbance w (in W_x) at step 0 with the response
delta_i = Phi^i B_w w of the nominal prediction. The construction of :mod:`.tube` needs less: after
the step, the shifted plan may also *correct* its offsets, c'_j = c_{j+1} + T_j w, which changes the
response to

    delta_0 = B_w,   delta_{i+1} = Phi delta_i + B T_i,      (per unit of w; T_i = 0 for i >= L)

and the constraint row r at prediction step j is tightened by

    sigma_j = sum_{i<j} |M delta_i + H T_i| w_bar         (M = G + H F, elementwise |.|, w_bar = W_x's half-widths)

The shift argument of :mod:`.tube` goes through unchanged (the new plan's row at step j is the old
one at j + 1 plus (M delta_j + H T_j) w, and sigma_{j+1} = sigma_j + |M delta_j + H T_j| w_bar), as
long as every correction falls inside the plan: L <= N_t. T = 0 is the fixed-gain tube; T free
is the affine disturbance feedback of Goulart, Kerrigan and Maciejowski (Automatica 42, 2006),
here in its time-invariant (shift-consistent) form, as in the parameterised tubes of Rakovic,
Kouvaritakis, Cannon, Panos and Findeisen (IEEE TAC 57(11), 2012): a convex search over responses
that contains the fixed-gain ones (up to the tail bound below).

The LP (:func:`response_lp`) maximises the relative room of the tube, as :mod:`.tube_gain` scores
a gain, over T_0 .. T_{L-1} and the terminal equilibrium xbar (A xbar = xbar):

    max t  s.t.  G xbar + sum_{i<L} a_i + tau |delta_L| w_bar + t s <= g,
                 -a_i <= (M delta_i + H T_i) diag(w_bar) <= a_i      (elementwise, summed over w's components)

where tau_{r,j} = sum_{k>=0} |M Phi^k|_{r,j} bounds the tail sum_{k>=0} |M Phi^k delta_L| w_bar
(|M Phi^k delta| <= |M Phi^k| |delta|), so the LP's room is a lower bound of the room of the tube
that is then built with this T (whose sigma is summed exactly). Rows of K that are opposite
(r and -r) share their absolute values. The LP is solved by HiGHS (sparse, with a time limit:
the caller's deadline). Nothing in the LP is part of a proof: the set built with T is certified
by :mod:`.tube_certificate`, which checks robust invariance under the policy including T.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
from scipy.linalg import null_space
from scipy.optimize import linprog

from ..constraints import ConstraintSet
from .result import W_INFLATION
from .tube_gain import Blocking, blocking_row, scaling_rows

__all__ = ["Response", "best_response", "response_lp", "response_lengths", "MAX_RESPONSE", "TAIL_TERMS"]

#: at most this many terms of the tail bound tau's series
TAIL_TERMS = 20_000


@dataclass(frozen=True, eq=False)
class Response:
    """The LP's answer: corrections T (L x m x n_w, per unit of w), its relative room (> 0: the
    tube has room), the blocking row at its optimum, and the LP's size and time."""

    T: np.ndarray
    rel_room: float
    blocking: Blocking
    L: int
    variables: int
    rows: int
    seconds: float
    status: str


#: the longest response tried (the LP's size grows with L^2)
MAX_RESPONSE = 64


def response_lengths(cs: ConstraintSet) -> list[int]:
    """The L tried in turn until the tube has room: twice the state dimension (at least 8), then
    doubled up to MAX_RESPONSE (measured on random two-input unstable plants, n = 4: L = 8 left
    three of six without room, L = 16 one; the response may need several times the
    controllability index of (A, B) to die out)."""
    L = max(2 * cs.model.n, 8)
    out = []
    while L < MAX_RESPONSE:
        out.append(L)
        L *= 2
    return out + [MAX_RESPONSE]


def _tail_bound(M: np.ndarray, Phi: np.ndarray) -> np.ndarray | None:
    """tau = sum_{k>=0} |M Phi^k| (elementwise), None when the series does not settle."""
    tau = np.zeros_like(M)
    P = M.copy()
    for k in range(TAIL_TERMS):
        a = np.abs(P)
        tau += a
        if k > M.shape[1] and float(np.max(a)) <= 1e-12 * max(1e-300, float(np.max(tau))):
            return tau
        P = P @ Phi
    return None


def _representatives(A: np.ndarray) -> np.ndarray:
    """rep[r]: the index of the first row equal to A_r or -A_r (to 1e-9), so opposite rows share
    their absolute values."""
    key = np.round(A, 9)
    first = np.argmax(np.abs(key) > 0, axis=1)
    sign = np.sign(key[np.arange(len(key)), first])
    sign[sign == 0] = 1.0
    canon = key * sign[:, None]
    _, idx, inv = np.unique(canon, axis=0, return_index=True, return_inverse=True)
    return idx[inv.ravel()]


def best_response(cs: ConstraintSet, F: np.ndarray, deadline: float) -> Response | None:
    """:func:`response_lp` for each L of :func:`response_lengths` until the tube has room (or the
    deadline): the first answer with room, else the best one (None if the LP never answered)."""
    best = None
    for L in response_lengths(cs):
        left = deadline - time.perf_counter()
        # a longer L costs about 4x the last LP (its size grows with L^2); keep time for the limit LP
        if left <= 0 or (best is not None and 5.0 * best.seconds > left):
            break
        r = response_lp(cs, F, deadline, L)
        if r is None:
            break
        if best is None or r.rel_room > best.rel_room:
            best = r
        if r.rel_room > 0:
            return best
    if best is not None and scaling_rows(cs).size:
        # no room: what could a smaller Delta U give? The same LP with the scaling rows alone
        lim = response_lp(cs, F, deadline, best.L, only_scaling=True)
        if lim is not None:
            best = replace(best, blocking=replace(best.blocking, limit=lim.rel_room))
    return best


def response_lp(cs: ConstraintSet, F: np.ndarray, deadline: float, L: int, only_scaling: bool = False
                ) -> Response | None:
    """T maximising the tube's relative room for the gain F and L corrections (module docstring);
    None when the LP gives no answer before ``deadline`` (perf_counter) or F does not stabilise.
    ``only_scaling``: the room of the rows whose bound scales with Delta U alone (the limit of
    what shrinking Delta U can give when W scales with it)."""
    t0 = time.perf_counter()
    mdl = cs.model
    n, m = mdl.n, mdl.m
    A, B, Bw = mdl.A, mdl.B, mdl.B_w
    Phi = A + B @ F
    if float(np.max(np.abs(np.linalg.eigvals(Phi)))) >= 1.0:
        return None
    L = int(L)
    G, H, g = cs.K.A[:, :n], cs.K.A[:, n:], cs.K.b
    M = G + H @ F
    w = cs.W_x.half * (1.0 + W_INFLATION)
    live = np.flatnonzero(w > 0)
    nw = live.size
    nr = G.shape[0]
    s_scale = np.maximum(np.abs(g), 1e-3 * float(np.max(np.abs(g))))
    tau = _tail_bound(M, Phi)
    if tau is None or nw == 0:
        return None
    rep = _representatives(np.hstack([M, H]))
    reps = np.unique(rep)
    R = reps.size
    pos = {int(r): i for i, r in enumerate(reps)}
    E = null_space(A - np.eye(n))
    q = E.shape[1]
    # variables: T (L, m, nw) | a (L, R, nw) | b (n, nw) | y (q) | t
    nT, na, nb = L * m * nw, L * R * nw, n * nw
    oT, oa, ob, oy, ot = 0, nT, nT + na, nT + na + nb, nT + na + nb + q
    nv = ot + 1

    # the columns of T_l[:, k] for every l < L and k: cols_T[k, l] (nw x L x m)
    cols_T = oT + (np.arange(L)[None, :, None] * nw + np.arange(nw)[:, None, None]) * m + np.arange(m)[None, None, :]

    # condensed response per unit column k (scaled by w_k): D0_i = M Phi^i B_w, D_{i,l} = M Phi^{i-1-l} B
    MPhi = [M]
    for _ in range(L):
        MPhi.append(MPhi[-1] @ Phi)
    MPhiB = [P @ B for P in MPhi]
    Bw_s = Bw[:, live] * w[live]
    rows, cols, vals, rhs = [], [], [], []
    nrow = 0

    def add(rr, cc, vv):
        rows.append(np.asarray(rr).ravel())
        cols.append(np.asarray(cc).ravel())
        vals.append(np.asarray(vv, float).ravel())

    # +-(M delta_i + H T_i)_{r,k} - a_{i,r,k} <= -+ (M Phi^i B_w w)_{r,k}
    for i in range(L):
        c0 = (MPhi[i] @ Bw_s)[reps]               # R x nw
        # coefficients of T_l[:, k] in row (i, r, k): M_r Phi^{i-1-l} B for l < i, H_r for l = i
        blocks = [MPhiB[i - 1 - l][reps] for l in range(i)] + [H[reps]]     # each R x m
        coef = np.stack(blocks, axis=1)            # R x (i+1) x m
        for sgn in (1.0, -1.0):
            r_idx = nrow + np.arange(R * nw).reshape(R, nw)
            # T part
            lcols = cols_T[:, : i + 1]                                   # nw x (i+1) x m
            rr = np.broadcast_to(r_idx[:, :, None, None], (R, nw, i + 1, m))
            cc = np.broadcast_to(lcols[None], (R, nw, i + 1, m))
            vv = np.broadcast_to(sgn * coef[:, None, :, :] * w[live][None, :, None, None], (R, nw, i + 1, m))
            add(rr, cc, vv)
            add(r_idx, oa + (i * R + np.arange(R))[:, None] * nw + np.arange(nw)[None, :], -np.ones((R, nw)))
            rhs.append((-sgn * c0).ravel())
            nrow += R * nw
    # +-delta_L[:, k] - b_{:, k} <= -+ (Phi^L B_w w)[:, k]
    PhiP = [np.eye(n)]
    for _ in range(L):
        PhiP.append(Phi @ PhiP[-1])
    dL0 = PhiP[L] @ Bw_s
    coefL = np.stack([PhiP[L - 1 - l] @ B for l in range(L)], axis=1)     # n x L x m
    for sgn in (1.0, -1.0):
        r_idx = nrow + np.arange(n * nw).reshape(n, nw)
        lcols = cols_T                                                # nw x L x m
        rr = np.broadcast_to(r_idx[:, :, None, None], (n, nw, L, m))
        cc = np.broadcast_to(lcols[None], (n, nw, L, m))
        vv = np.broadcast_to(sgn * coefL[:, None, :, :] * w[live][None, :, None, None], (n, nw, L, m))
        add(rr, cc, vv)
        add(r_idx, ob + np.arange(n * nw).reshape(n, nw), -np.ones((n, nw)))
        rhs.append((-sgn * dL0).ravel())
        nrow += n * nw
    # room: G_r E y + sum_{i,k} a_{i,rep(r),k} + sum_{j,k} tau_{r,j} b_{j,k} + t s_r <= g_r
    room_rows = scaling_rows(cs) if only_scaling else range(nr)
    for r in room_rows:
        pr = pos[int(rep[r])]
        ac = oa + (np.arange(L)[:, None] * R + pr) * nw + np.arange(nw)[None, :]
        add(np.full(ac.size, nrow), ac, np.ones(ac.size))
        bc = ob + np.arange(n * nw)
        add(np.full(bc.size, nrow), bc, np.repeat(tau[r], nw))
        if q:
            add(np.full(q, nrow), oy + np.arange(q), G[r] @ E)
        add([nrow], [ot], [s_scale[r]])
        rhs.append(np.array([g[r]]))
        nrow += 1
    A_ub = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(nrow, nv))
    b_ub = np.concatenate(rhs)
    c = np.zeros(nv)
    c[ot] = -1.0
    c[oa:ob] = 1e-6            # among the optimal responses, a small one
    bounds = [(None, None)] * nT + [(0, None)] * (na + nb) + [(None, None)] * q + [(None, 1.0)]
    left = deadline - time.perf_counter()
    if left <= 0:
        return None
    res = linprog(c, A_ub=A_ub, b_ub=b_ub, bounds=bounds, method="highs", options={"time_limit": float(left)})
    if res.status != 0 or res.x is None:
        return None
    x = res.x
    # the LP's T is per unit of w (its rows carry w_k); components with w_k = 0 get no correction
    T = np.zeros((L, m, cs.W_x.dim))
    T[:, :, live] = x[oT:oT + nT].reshape(L, nw, m).transpose(0, 2, 1)
    y = x[oy:oy + q]
    x_bar = E @ y if q else np.zeros(n)
    sig = np.zeros(nr)
    a = x[oa:ob].reshape(L, R, nw)
    bL = x[ob:oy].reshape(n, nw)
    for r in range(nr):
        sig[r] = a[:, pos[int(rep[r])], :].sum() + tau[r] @ bL.sum(axis=1)
    slack = (g - G @ x_bar - sig) / s_scale
    r = int(np.argmin(slack))
    blk = blocking_row(cs, r, sig, x_bar)
    return Response(T, float(x[ot]), blk, L, nv, nrow, time.perf_counter() - t0, res.message)
