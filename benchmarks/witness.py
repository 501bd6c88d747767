"""An independent existence check ("witness") for a robust control invariant (RCI) set of the
incremental model: a disturbance-feedback tube LP. It imports nothing from
``controller_node.core.rci`` (only the ConstraintSet's matrices, or plain arrays: :class:`TubeData`).

Data: x+ = A x + B du + B_w w_x, K = {(x, du) : G x + H du <= g} (the rows of ``ConstraintSet.K``,
unit norm) and W_x = {|w| <= w_bar}; write w = diag(w_bar) e, |e| <= 1, E = B_w diag(w_bar)
(columns with w_bar = 0 dropped; n_w columns).

The LP
------
A disturbance response R_i = (P_i, Q_i), P_i (n x n_w) the state and Q_i (m x n_w) the input
response i steps after a disturbance,

    P_0 = E,   P_{i+1} = A P_i + B Q_i,   P_L = 0  (finite impulse response, FIR, of length L),

and an equilibrium xbar (A xbar = xbar, du = 0 there; ``xbar="free"``: xbar = N z with N a basis of
the null space of A - I; ``"origin"``: xbar = 0):

    max t   s.t.   G_r xbar + sigma_r + t <= g_r   for every row r of K,
                   sigma = sigma_L,   sigma_j = sum_{i<j} |[G H] R_i| 1   (row-wise; 1: sum over the n_w columns).

Sparse (scipy.optimize.linprog, ``method="highs-ipm"``: HiGHS's interior point, 4-6x faster here
than ``"highs"``'s dual simplex on these staged LPs): the P_i are variables tied by the equalities;
|.| by auxiliary variables a >= +-(G_r P_i + H_r Q_i), one set for each pair of opposite rows
(r, -r) of K; partial sums S_j >= sigma_j per pair, so that no row runs over all L n_w
auxiliaries (a staged, banded LP).

Claim: t >= 0 implies that a non-empty RCI set exists for this Delta U.

Proof. Take N >= L (sigma_j = sigma_L for j >= L; sigma_j is non-decreasing in j). Let X be the set
of x for which a nominal plan v_0..v_{N-1} exists with s_0 = x, s_{j+1} = A s_j + B v_j,
G s_j + H v_j + sigma_j <= g (j < N), s_N an equilibrium (A s_N = s_N) and G s_N + sigma_N <= g.

* xbar in X: the plan v_j = 0 gives s_j = xbar and G xbar + sigma_j <= G xbar + sigma_L <= g - t.
* Every x in X has an admissible input: (x, v_0) in K (the j = 0 row; sigma_0 = 0).
* RCI: for x in X with plan v apply du = v_0; with the disturbance E e, |e| <= 1, x+ = s_1 + P_0 e.
  The shifted plan v'_j = v_{j+1} + Q_j e (v_N := 0, Q_j := 0 for j >= L) has s'_j = s_{j+1} + P_j e
  by induction (s'_{j+1} = A s_{j+1} + B v_{j+1} + (A P_j + B Q_j) e = s_{j+2} + P_{j+1} e, with
  s_{N+1} := A s_N = s_N), so s'_N = s_N + P_N e = s_N (FIR: P_j = 0 for j >= L) is the same
  equilibrium and the terminal row holds unchanged; for j < N
      G s'_j + H v'_j + sigma_j = G s_{j+1} + H v_{j+1} + [G H] R_j e + sigma_j
                                <= G s_{j+1} + H v_{j+1} + sigma_{j+1}  <= g
  by |[G H] R_j e| <= |[G H] R_j| 1 and sigma_{j+1} = sigma_j + |[G H] R_j| 1 (for j = N - 1 the
  last term is the terminal row: v_N = 0, s_{N} = s_N). So x+ in X for every disturbance.   []

A tail instead of P_L = 0 (``tail=True``; contains the FIR LP, P_L = 0 being one choice)
----------------------------------------------------------------------------------------
FIR needs L >= the controllability index and, for slow plants, an L long enough to bring the
response to zero (random cascades at T_s = 0.2 s: L = 80..160 and LPs of 10^5 variables). With a
tail, P_L is free and the response continues after L steps with a fixed gain, Q_j = -K_f P_j,
P_{j+1} = (A - B K_f) P_j for j >= L (K_f: the LQR gain of (A, B) with weights I, computed here).
The proof above holds with N = infinity (no terminal row: plans of infinite length, s'_j = s_{j+1}
+ P_j e for every j), provided sigma_inf = sum_i |[G H] R_i| 1 is finite and used for sigma_L. The
LP bounds the tail by the triangle inequality over the coordinates of P_L in a basis T (the real
eigenvectors of A_K = A - B K_f, :data:`TAIL_BASIS`; the unit basis where they are ill-conditioned),

    sum_{j >= L} |[G H] R_j| 1  <=  F |T^{-1} P_L| 1,   F_{r,i} >= sum_{j >= 0} |[G H]_r [I; -K_f] A_K^j t_i|,

with F summed to ||A_K^J|| <= 1e-12 plus the bound ||[G H]_r [I; -K_f]|| ||t_i|| q/(1-q) sum_{s<J}
||A_K^s|| on the rest, q = ||A_K^J|| (sub-multiplicativity: ||A_K^{lJ+s}|| <= q^l ||A_K^s||). In the
modal basis the tail of a real mode is bounded exactly, so t does not fall as L doubles (a
length-L answer continued by K_f for L steps is one of length 2L; complex pairs and the remainder
bound aside); in the unit basis it may (measured: t fell from L = 10 to 20).

Checked, not trusted
--------------------
The LP's Q_i are kept, the P_i recomputed from them by the recursion, and t recomputed
(``Witness.t``; ``t_lp`` is the LP's value): FIR after removing the round-off end residual P_L by
the least-norm correction of the Q_i over the window (|P_L| is then at round-off, else no
verdict), with a tail by adding F |T^{-1} P_L| 1 for the recomputed P_L. "exists" means t > WITNESS_TOL
(absolute; the rows of K have unit norm). L: one given, or max(10, controllability index)
doubled while t improves by more than L_IMPROVE (2 %), up to L_MAX, within ``max_seconds``
(``stop_at_exists``: until t > WITNESS_TOL, all a verdict needs).

The witness is only sufficient: "none found" proves nothing (one disturbance response of bounded
length and one equilibrium may be too weak where the maximal RCI set is non-empty).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.linalg import null_space
from scipy.optimize import linprog

__all__ = ["TubeData", "Witness", "tube_witness", "witness_constraints", "controllability_index", "WITNESS_TOL"]

#: "exists" needs the recomputed margin above this (rows of K have unit norm)
WITNESS_TOL = 1e-8
#: the longest response tried (FIR, or before the tail)
L_MAX = 160
#: stop doubling L when t improves by less than this fraction
L_IMPROVE = 0.02
#: no further doubling once the witness has used this much time
WITNESS_SECONDS = 45.0


@dataclass(frozen=True, eq=False)
class TubeData:
    """What the witness reads: x+ = A x + B du + B_w w, |w| <= w_bar, G x + H du <= g."""

    A: np.ndarray
    B: np.ndarray
    B_w: np.ndarray
    G: np.ndarray
    H: np.ndarray
    g: np.ndarray
    w_bar: np.ndarray

    @classmethod
    def from_constraint_set(cls, cs) -> "TubeData":
        mdl = cs.model
        n = mdl.A.shape[0]
        KA, Kb = np.asarray(cs.K.A, float), np.asarray(cs.K.b, float)
        return cls(np.asarray(mdl.A, float), np.asarray(mdl.B, float), np.asarray(mdl.B_w, float),
                   KA[:, :n], KA[:, n:], Kb, np.asarray(cs.W_x.half, float).ravel())


@dataclass(eq=False)
class Witness:
    """The witness's answer; with the response (P_i, Q_i), sigma_j and xbar for a check."""

    exists: bool
    t: float                  # recomputed margin (the verdict's number)
    t_lp: float               # the LP's optimum
    L: int
    worst: float              # max_r (G_r xbar + sigma_r) / g_r: the fraction of the room used
    status: str               # "ok", "infeasible" (FIR: L too short), "lp failed ...", ...
    seconds: float
    xbar: np.ndarray | None = None
    P: list = field(default_factory=list)      # P_0 .. P_L (FIR: P_L at round-off)
    Q: list = field(default_factory=list)      # Q_0 .. Q_{L-1}
    sigma: np.ndarray | None = None            # (L + 1) x rows: sigma_j (tail: last row + F |T^-1 P_L| 1)
    fir_residual: float = np.nan
    tries: list = field(default_factory=list)  # (L, t) per LP solved
    data: TubeData | None = None
    E: np.ndarray | None = None                # B_w diag(w_bar), zero columns dropped
    tail: bool = False                         # P_L free, continued by a fixed gain (else FIR)
    K_f: np.ndarray | None = None              # the tail's gain: du = -K_f x after L steps

    def text(self) -> str:
        kind = "+tail" if self.tail else ""
        if self.exists:
            return f"exists t={self.t:.2g} L={self.L}{kind}"
        if self.status != "ok":
            return f"none found ({self.status})"
        return f"none found t={self.t:.2g} L={self.L}{kind}"


def controllability_index(A: np.ndarray, B: np.ndarray) -> int | None:
    """Smallest k with rank [B, AB, ..., A^{k-1} B] = n (None: not controllable)."""
    n = A.shape[0]
    blocks, M = [], B
    for k in range(1, n + 1):
        blocks.append(M)
        C = np.hstack(blocks)
        if np.linalg.matrix_rank(C, tol=1e-10 * max(1.0, np.linalg.norm(C, 2))) == n:
            return k
        M = A @ M
    return None


def _row_classes(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of M (unit norm) grouped with their opposites: (class of each row, one representative
    row per class); |r R| = |-r R| so a pair shares its auxiliary variables."""
    keys: dict[tuple, int] = {}
    cls = np.empty(M.shape[0], int)
    reps = []
    for r, row in enumerate(M):
        key = tuple(np.round(row, 9) + 0.0)
        neg = tuple(np.round(-row, 9) + 0.0)
        if key in keys:
            cls[r] = keys[key]
        elif neg in keys:
            cls[r] = keys[neg]
        else:
            keys[key] = cls[r] = len(reps)
            reps.append(row)
    return cls, np.array(reps).reshape(-1, M.shape[1])


#: the basis in which the tail is bounded entry by entry: "modal" (real eigenvectors of A_K) or "unit"
TAIL_BASIS = "modal"


def _modal_basis(AK: np.ndarray) -> np.ndarray:
    """Real eigenvector basis of AK (a complex pair gives its real and imaginary parts), unit
    columns; the unit basis where it is ill-conditioned."""
    n = AK.shape[0]
    lam, V = np.linalg.eig(AK)
    cols, used = [], np.zeros(n, bool)
    for i in range(n):
        if used[i]:
            continue
        used[i] = True
        if abs(lam[i].imag) <= 1e-12 * max(1.0, abs(lam[i])):
            cols.append(V[:, i].real)
            continue
        tol = 1e-9 * max(1.0, abs(lam[i]))
        j = next((j for j in range(i + 1, n) if not used[j] and abs(lam[j] - lam[i].conj()) <= tol), None)
        if j is None:
            return np.eye(n)
        used[j] = True
        cols += [V[:, i].real, V[:, i].imag]
    T = np.array(cols).T
    T = T / np.linalg.norm(T, axis=0)[None, :]
    return T if T.shape == (n, n) and np.linalg.cond(T) < 1e8 else np.eye(n)


def _tail_gain(d: TubeData, basis: str | None = None):
    """The tail of the response after L steps (``tail=True``): du = -K_f x with K_f the LQR gain of
    (A, B) (weights I), a basis T (columns t_i; :data:`TAIL_BASIS`) and F (rows x n) with

        F_{r,i} >= sum_{j>=0} |[G H]_r [I; -K_f] A_K^j t_i|    (A_K = A - B K_f),

    the sum to the J where ||A_K^J|| <= 1e-12 plus the bound ||[G H]_r [I; -K_f]|| ||t_i|| q/(1-q)
    sum_{s<J} ||A_K^s||, q = ||A_K^J|| (2-norms). The tail of a response column p = P_L e_k then
    costs at most F |T^{-1} p|. Returns (K_f, F, T^{-1}), or None if no such gain."""
    from scipy.linalg import solve_discrete_are

    A, B = d.A, d.B
    n, m = B.shape
    try:
        X = solve_discrete_are(A, B, np.eye(n), np.eye(m))
        K = np.linalg.solve(np.eye(m) + B.T @ X @ B, B.T @ X @ A)
    except (np.linalg.LinAlgError, ValueError):
        return None
    AK = A - B @ K
    if not np.all(np.isfinite(AK)) or np.max(np.abs(np.linalg.eigvals(AK))) >= 1 - 1e-9:
        return None
    T = _modal_basis(AK) if (basis or TAIL_BASIS) == "modal" else np.eye(n)
    MK = np.hstack([d.G, d.H]) @ np.vstack([np.eye(n), -K])           # rows x n
    F = np.zeros_like(MK)
    Aw, S_J, q = np.eye(n), 0.0, 1.0
    for _ in range(20000):
        F += np.abs(MK @ Aw @ T)
        S_J += np.linalg.norm(Aw, 2)
        Aw = AK @ Aw
        q = np.linalg.norm(Aw, 2)
        if q <= 1e-12:
            break
    if q >= 1:
        return None
    F += np.outer(np.linalg.norm(MK, axis=1), np.linalg.norm(T, axis=0)) * (q / (1 - q) * S_J)
    return K, F, np.linalg.inv(T)


def _tube_lp(d: TubeData, E: np.ndarray, L: int, N_eq: np.ndarray, F: np.ndarray | None = None,
             Tinv: np.ndarray | None = None, method: str = "highs-ipm"):
    """Solve the tube LP for length L; returns (status, t_lp, Q list, z) (xbar = N_eq z).

    Variables, in this order: Q_0..Q_{L-1} (m x n_w each, column-major), P_1..P_{L-1} (n x n_w;
    and P_L if ``F`` is given, else P_L = 0), a_{i} (n_c x n_w: |G_c P_i + H_c Q_i| <= a_i for the
    n_c classes of opposite rows), the partial sums S_j >= sum_{i<j} sum_k a_{i,:,k} (n_c each,
    j = 1..L: a staged LP, no constraint row over all L n_w auxiliaries), with ``F`` b >= |P_L|
    (the tail's bound F_c b_k is added to row r's sum), z (xbar = N_eq z) and t."""
    A, B = d.A, d.B
    n, m = B.shape
    nw = E.shape[1]
    M = np.hstack([d.G, d.H])
    cls, reps = _row_classes(M)
    nc, nr, dz = reps.shape[0], M.shape[0], N_eq.shape[1]
    Gc, Hc = reps[:, :n], reps[:, n:]
    tail = F is not None
    nPb = L if tail else L - 1                            # P blocks: P_1 .. P_{nPb}
    sizes = dict(Q=L * m * nw, P=nPb * n * nw, a=L * nc * nw, S=L * nc, b=n * nw if tail else 0, z=dz, t=1)
    off, o = {}, 0
    for k, v in sizes.items():
        off[k] = o
        o += v
    nvar = o
    csr = sp.csr_matrix

    def rows(nrow: int, **blocks):
        """One block row of constraints: {variable block: matrix}."""
        parts = []
        for k, v in sizes.items():
            parts.append(csr(blocks[k]) if k in blocks else csr((nrow, v)))
        return sp.hstack(parts, format="csr")

    Ik, IL, Inc = sp.identity(nw, format="csr"), sp.identity(L, format="csr"), sp.identity(nc, format="csr")
    KA, KB = sp.kron(Ik, csr(A)), sp.kron(Ik, csr(B))
    KG, KH = sp.kron(Ik, csr(Gc)), sp.kron(Ik, csr(Hc))
    vecE = E.reshape(-1, order="F")                       # column-major: column k of E is a block
    sub = sp.eye(L, nPb, k=-1)                            # step i reads P_i = P-block i - 1
    # equalities: P_{i+1} - A P_i - B Q_i = 0, i = 0..L-1 (P_0 = E known; P_L = 0 unless tail)
    eq = rows(L * n * nw, Q=sp.kron(IL, -KB),
              P=sp.kron(sp.eye(L, nPb), sp.identity(n * nw)) + sp.kron(sub, -KA))
    b_eq = np.zeros(L * n * nw)
    b_eq[:n * nw] = KA @ vecE
    # +-(G_c P_i + H_c Q_i) - a_i <= -+G_c P_0 [i = 0]
    lin_Q, lin_P = sp.kron(IL, KH), sp.kron(sub, KG)
    na = sizes["a"]
    up = rows(na, Q=lin_Q, P=lin_P, a=-sp.identity(na))
    dn = rows(na, Q=-lin_Q, P=-lin_P, a=-sp.identity(na))
    c0 = np.zeros(na)
    c0[:nc * nw] = KG @ vecE
    # S_j - S_{j+1} + sum_k a_{j,:,k} <= 0  (S_0 = 0)
    cum = rows(sizes["S"], a=sp.kron(IL, sp.kron(csr(np.ones((1, nw))), Inc)),
               S=sp.kron(IL, -Inc) + sp.kron(sp.eye(L, L, k=-1), Inc))
    # G_r N z + S_{L, c(r)} [+ F_r b] + t <= g_r
    onehot = csr((np.ones(nr), (np.arange(nr), cls)), shape=(nr, nc))
    mainb = dict(S=sp.hstack([csr((nr, (L - 1) * nc)), onehot]), z=csr(d.G @ N_eq), t=csr(np.ones((nr, 1))))
    blocks = [up, dn, cum]
    rhs = [-c0, c0, np.zeros(sizes["S"])]
    if tail:
        nb = n * nw
        PL = sp.hstack([csr((nb, (L - 1) * n * nw)), sp.kron(Ik, csr(Tinv))])  # T^{-1} P_L
        blocks += [rows(nb, P=PL, b=-sp.identity(nb)), rows(nb, P=-PL, b=-sp.identity(nb))]
        rhs += [np.zeros(nb), np.zeros(nb)]
        mainb["b"] = sp.kron(csr(np.ones((1, nw))), csr(F))                  # sum_k F_r b_k
    blocks.append(rows(nr, **mainb))
    rhs.append(d.g)
    A_ub = sp.vstack(blocks, format="csr")
    b_ub = np.concatenate(rhs)
    c = np.zeros(nvar)
    c[-1] = -1.0
    lb = np.full(nvar, -np.inf)
    ub = np.full(nvar, np.inf)
    lb[off["a"]:off["z"]] = 0.0                             # a, S, b >= 0
    ub[-1] = 1e6
    res = linprog(c, A_ub=A_ub, b_ub=b_ub, A_eq=eq, b_eq=b_eq, bounds=np.column_stack([lb, ub]), method=method)
    if res.status == 2:
        return "infeasible", -np.inf, None, None
    if res.status != 0 or res.x is None:
        return f"lp failed: {res.message[:40]}", -np.inf, None, None
    x = res.x
    Q = [x[i * m * nw:(i + 1) * m * nw].reshape(m, nw, order="F") for i in range(L)]
    return "ok", float(x[-1]), Q, x[off["z"]:off["z"] + dz]


def _verify(d: TubeData, E: np.ndarray, Q: list, xbar: np.ndarray, F: np.ndarray | None = None,
            Tinv: np.ndarray | None = None):
    """P_i from the Q_i by the recursion, sigma_j and the margin recomputed: (t, worst, P, Q,
    sigma, |P_L|). FIR (``F`` None): the round-off end residual P_L first removed by the
    least-norm correction of the Q_i over the whole window; with a tail, its bound F |T^-1 P_L| 1 is
    added to sigma_L (the last row of ``sigma`` is then sigma_L + tail)."""
    A, B = d.A, d.B
    L = len(Q)

    def responses(Q):
        P = [E]
        for i in range(L):
            P.append(A @ P[-1] + B @ Q[i])
        return P

    P = responses(Q)
    m = B.shape[1]
    if F is None:
        # P_L(delta) = P_L + sum_i A^{L-1-i} B delta_i: least-norm delta with P_L(delta) = 0
        pw, blocks = B, []
        for _ in range(L):
            blocks.append(pw)
            pw = A @ pw
        ctrb = np.hstack(blocks[::-1])                        # [A^{L-1} B, ..., A B, B]
        delta = -np.linalg.lstsq(ctrb, P[-1], rcond=None)[0]
        Q = [Q[i] + delta[i * m:(i + 1) * m] for i in range(L)]
        P = responses(Q)
    M = np.hstack([d.G, d.H])
    sigma = np.zeros((L + 1, M.shape[0]))
    for i in range(L):
        sigma[i + 1] = sigma[i] + np.abs(M @ np.vstack([P[i], Q[i]])).sum(axis=1)
    if F is not None:
        sigma[L] += (F @ np.abs(Tinv @ P[-1])).sum(axis=1)
        res = 0.0
    else:
        res = float(np.max(np.abs(P[-1]))) if P[-1].size else 0.0
    lhs = d.G @ xbar + sigma[-1]
    t = float(np.min(d.g - lhs))
    pos = d.g > 1e-12
    worst = float(np.max(lhs[pos] / d.g[pos])) if np.any(pos) else np.nan
    return t, worst, P, Q, sigma, res


def tube_witness(data, xbar: str = "free", L: int | None = None, tail: bool = False,
                 max_seconds: float = WITNESS_SECONDS, method: str = "highs-ipm",
                 stop_at_exists: bool = False) -> Witness:
    """The disturbance-feedback tube LP (module docstring) for ``data`` (a :class:`TubeData` or a
    ``ConstraintSet``). ``xbar``: ``"free"`` (in the null space of A - I) or ``"origin"``. ``L``:
    one length; None: doubled from max(10, controllability index) while t improves by more than
    :data:`L_IMPROVE` (and the next LP fits in ``max_seconds``; ``stop_at_exists``: or until t >
    WITNESS_TOL, all a verdict needs). ``tail``: P_L free, the response
    continued by a fixed LQR gain after L steps and its cost bounded (:func:`_tail_gain`); False:
    FIR, P_L = 0."""
    t0 = time.perf_counter()
    if xbar not in ("free", "origin"):
        raise ValueError("xbar must be 'free' or 'origin'")
    d = data if isinstance(data, TubeData) else TubeData.from_constraint_set(data)
    n = d.A.shape[0]
    keep = d.w_bar > 0
    E = d.B_w[:, keep] * d.w_bar[keep][None, :]
    if E.shape[1] == 0:                                       # no disturbance: one zero column
        E = np.zeros((n, 1))
    N_eq = null_space(d.A - np.eye(n)) if xbar == "free" else np.zeros((n, 0))
    F = K_f = Tinv = None
    if tail:
        tg = _tail_gain(d)
        if tg is None:
            return Witness(False, -np.inf, -np.inf, 0, np.nan, "no stabilising tail gain", time.perf_counter() - t0,
                           data=d, E=E)
        K_f, F, Tinv = tg
    if L is not None:
        schedule = [int(L)]
    else:
        kappa = controllability_index(d.A, d.B)
        L0 = max(10, kappa or n)
        schedule = [L0]
        while schedule[-1] * 2 <= L_MAX:
            schedule.append(schedule[-1] * 2)
    best: Witness | None = None
    tries, last_lp = [], 0.0
    for Lk in schedule:
        if tries and time.perf_counter() - t0 + 2.2 * last_lp * Lk / (2 * tries[-1][0]) > max_seconds:
            break                                            # the next LP would not fit
        t1 = time.perf_counter()
        status, t_lp, Q, z = _tube_lp(d, E, Lk, N_eq, F, Tinv, method)
        last_lp = time.perf_counter() - t1
        if status != "ok":
            tries.append((Lk, -np.inf))
            if best is None:
                best = Witness(False, -np.inf, -np.inf, Lk, np.nan, status, 0.0, data=d, E=E)
            continue
        xb = N_eq @ z if N_eq.shape[1] else np.zeros(n)
        t, worst, P, Qc, sigma, res = _verify(d, E, Q, xb, F, Tinv)
        tries.append((Lk, t))
        ok = res <= 1e-9 * max(1.0, float(np.max(np.abs(E))))
        w = Witness(bool(ok and t > WITNESS_TOL), t, t_lp, Lk, worst, "ok" if ok else f"|P_L| = {res:.1e}",
                    0.0, xb, P, Qc, sigma, res, tries, d, E)
        prev = best if best is not None and best.status == "ok" else None
        if prev is None or w.t > prev.t:
            best = w
        if prev is not None and w.t - prev.t <= L_IMPROVE * max(abs(prev.t), 1e-9):
            break
        if stop_at_exists and best.exists:
            break
    best.tries = tries
    best.tail, best.K_f = tail, K_f
    best.seconds = time.perf_counter() - t0
    return best


def witness_constraints(port, model, limits, du):
    """The ConstraintSet of a round with step bound ``du``, as Algorithm 1 builds it: U = U_p n U_a,
    W_x, W_u from the actuator's answer (raises NoRoomError where W_u leaves no room)."""
    from controller_node.core.constraints import constraint_set

    decl = port.declare()
    lim = limits.with_input_range(decl.u_min, decl.u_max)
    sp_ = model.sampled
    ans = port.error_sets(np.asarray(du, float), sp_.ts, sp_.plant.A, sp_.plant.B_physical)
    return constraint_set(model, lim, du, ans.W_x, ans.W_u)
