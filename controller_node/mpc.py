"""The MPC (18)-(19) as a dense condensed QP, set up once; only vectors change per step.

    min  sum_{h<N} (x_h - x_e)' Q (x_h - x_e) + Delta u_h' R Delta u_h + (x_N - x_e)' P (x_N - x_e)
    s.t. x_{h+1} = A x_h + B Delta u_h,  x_0 = x(k)                                   (18a)-(18c)
         Delta u_h in C_Delta_u(x_h),  h = 0..N-1                                     (18d)
    u(k) = v(k) + Delta u_0*                                                          (19)

Tracking: the cost is on deviations from the equilibrium x_e of the reference (Delta u_e = 0),
with P from the Riccati equation (Remark 1, step 1).

Deviation from (18e): Remark 1's terminal set X_N depends on the equilibrium, which changes with
the reference; a QP set up once cannot change its constraint matrix. We use X_N = C, which (18d)
already implies at h = N-1 (Delta u in C_Delta_u(x) keeps A x + B Delta u in C). C is control
invariant, so items 1, 2 and 4 of Assumption 1 hold for every N and the QP is feasible at every
x(k) in C, which is all that Theorem 1 (constraint satisfaction) uses; item 3 (the Lyapunov
decrease of Theorem 2) is not enforced. ``invariance.terminal_ingredients`` computes the Remark 1
ingredients for a given equilibrium and the horizon they would need.

Condensed form, z = (Delta u_0, ..., Delta u_{N-1}):

    min 1/2 z' H z + c' z   s.t.  z_lo <= z <= z_hi  (the Delta u box of (18d)),
                                  M z <= g - S x(k)  (the other rows of (18d), all h),
    c = F_0 x(k) + F_e x_e.

QP back ends (``solver=``): DAQP (default; dual active set, its workspace is set up once, only
f and the upper bounds are written per step, and each solve starts from the previous working
set) and PIQP (interior point, kept and tested). Both act only on a solved status; H > 0 makes
the optimum unique, so they agree (Delta u_0 within 1e-8 on the case study). Per step one
matrix-vector product gives every vector a solve needs (the bounds g - S x, C's slack
b_C - A_C x for the membership test, and the linear cost c), written straight into the buffers
the solver reads.

Offline, rows of M z <= g - S x_0 that are implied by the others, the z box and x_0 in C are
removed (see :func:`prune_rows`: duplicates and an interval test first, then LPs, within a time
budget; rows not examined in time are kept, which is always sound). At run time a state outside
C (the robust guarantee already lost) is solved with the unpruned rows, so that the answer is the
paper's problem, infeasibility included.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import daqp
import numpy as np
import piqp
from scipy.optimize import linprog

from .invariance import ConstraintSet, admissible_inputs, lqr
from .polytope import ABS_TOL, Polytope

__all__ = ["MPC", "MPCStep", "PruneResult", "prune_rows", "SOLVERS", "DEFAULT_PRUNE_BUDGET_S"]

log = logging.getLogger(__name__)

#: QP back ends of :class:`MPC` (the first is the default).
SOLVERS = ("daqp", "piqp")
#: time budget of ``prune="auto"`` (seconds, counted from the start of the pruning)
DEFAULT_PRUNE_BUDGET_S = 2.0
#: a row counts as implied when its maximum over the others exceeds its bound by at most this
#: (rows are normalised, so it is a distance in the (z, x_0) space)
PRUNE_TOL = 1e-9
#: up to this many rows of C, whether x is in C is checked on a Python list (MPC.solve)
SMALL_C_ROWS = 64
#: DAQP's feasibility tolerance (its default 1e-6 is coarse next to Delta u_max ~ 5e-3 rad)
DAQP_PRIMAL_TOL = 1e-9
#: PIQP's stopping tolerances (absolute, relative)
PIQP_EPS_ABS = 1e-10
PIQP_EPS_REL = 1e-11
#: "no bound" for DAQP (its DAQP_INF)
DAQP_INF = 1e30
#: progress lines during pruning, at most one per this many seconds
PROGRESS_EVERY_S = 1.0

_DAQP_STATUS = {
    1: "DAQP_EXIT_OPTIMAL",
    2: "DAQP_EXIT_SOFT_OPTIMAL",
    4: "DAQP_EXIT_OPTIMAL_INEXACT",
    -1: "DAQP_EXIT_INFEASIBLE",
    -2: "DAQP_EXIT_CYCLE",
    -3: "DAQP_EXIT_UNBOUNDED",
    -4: "DAQP_EXIT_ITERLIMIT",
    -5: "DAQP_EXIT_NONCONVEX",
    -6: "DAQP_EXIT_OVERDETERMINED_INITIAL",
    -7: "DAQP_EXIT_TIMELIMIT",
    -8: "DAQP_EXIT_UNSUPPORTED",
}
_PIQP_STATUS = {getattr(piqp, n): n for n in dir(piqp) if n.startswith("PIQP_")}


class MPCStep(NamedTuple):
    """One solve: the first step change, the status, whether x was in C, the whole plan (a
    named tuple: built on every step)."""

    du: np.ndarray
    solved: bool
    status: str
    in_C: bool
    plan: np.ndarray


@dataclass(frozen=True)
class PruneResult:
    """Outcome of :func:`prune_rows`: which rows stay, how many were examined, how long it took."""

    keep: np.ndarray
    examined: int
    seconds: float
    complete: bool
    lps: int


class MPC:
    """Condensed MPC (18)-(19). Build once per contract; call :meth:`solve` every period.

    ``prune``: ``"auto"`` (default) removes implied rows of (18d) within ``prune_budget_s``
    seconds (default :data:`DEFAULT_PRUNE_BUDGET_S`; rows not examined in time stay),
    ``True`` prunes until every row is examined unless a budget is given, ``False`` keeps all rows.
    ``solver``: ``"daqp"`` (default) or ``"piqp"``; both give the same Delta u_0.

    Attributes: ``rows`` / ``rows_full`` (rows of M after / before pruning), ``kept_rows`` (their
    indices in the unpruned M), ``rows_examined``, ``prune_seconds``, ``prune_complete`` (every row
    was examined), ``prune_lps``, ``solver``.
    """

    def __init__(self, cs: ConstraintSet, C: Polytope, Q, R, N: int, prune: bool | str = "auto", *,
                 prune_budget_s: float | None = None, solver: str = "daqp"):
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(map(repr, SOLVERS))}, got {solver!r}")
        if isinstance(prune, str) and prune != "auto" or prune not in (True, False, "auto"):
            raise ValueError(f"prune must be True, False or 'auto', got {prune!r}")
        prune = prune if isinstance(prune, str) else bool(prune)
        if prune_budget_s is not None and not (float(prune_budget_s) > 0):
            raise ValueError(f"prune_budget_s must be > 0 seconds (or None), got {prune_budget_s!r}")
        if int(N) < 1:
            raise ValueError(f"horizon N must be >= 1, got {N!r}")
        mdl = cs.model
        n, m = mdl.n, mdl.m
        N = int(N)
        self.n, self.m, self.N = n, m, N
        self.C = C
        self.solver = solver
        nz = N * m
        Qm = np.diag(np.asarray(Q, float)) if np.ndim(Q) == 1 else np.asarray(Q, float)
        Rm = np.diag(np.asarray(R, float)) if np.ndim(R) == 1 else np.asarray(R, float)
        if Qm.shape != (n, n) or Rm.shape != (m, m):
            raise ValueError(f"Q must be {n}x{n} (or {n} diagonal entries) and R {m}x{m} (or {m}), "
                             f"got {Qm.shape} and {Rm.shape}")
        P, _ = lqr(mdl, Qm, Rm)
        self.P = P
        A, B = mdl.A, mdl.B
        # prediction x_h = Phi_h x0 + Gam_h z, h = 0..N
        Phi = [np.linalg.matrix_power(A, h) for h in range(N + 1)]
        Gam = np.zeros((N + 1, n, nz))
        for h in range(1, N + 1):
            for j in range(h):
                Gam[h][:, j * m : (j + 1) * m] = Phi[h - 1 - j] @ B
        Qbar = [Qm] * (N - 1) + [P]
        H = np.kron(np.eye(N), Rm)
        F0 = np.zeros((nz, n))
        Fe = np.zeros((nz, n))
        for h in range(1, N + 1):
            H += Gam[h].T @ Qbar[h - 1] @ Gam[h]
            F0 += Gam[h].T @ Qbar[h - 1] @ Phi[h]
            Fe -= Gam[h].T @ Qbar[h - 1]
        self._H = 2.0 * (H + H.T) / 2.0
        self._F0, self._Fe = 2.0 * F0, 2.0 * Fe
        # (18d): G_x x_h + G_u du_h <= g, rows of the lifted C_Delta_u without the du box
        L = admissible_inputs(cs, C)
        box = np.all(np.abs(L.A[:, :n]) < 1e-14, axis=1) & (np.count_nonzero(np.abs(L.A[:, n:]) > 1e-14, axis=1) == 1)
        Gx, Gu, g = L.A[~box, :n], L.A[~box, n:], L.b[~box]
        rows_M, rows_S, rows_g = [], [], []
        for h in range(N):
            E = np.zeros((m, nz))
            E[:, h * m : (h + 1) * m] = np.eye(m)
            rows_M.append(Gx @ Gam[h] + Gu @ E)
            rows_S.append(Gx @ Phi[h])
            rows_g.append(g)
        M, S, gg = np.vstack(rows_M), np.vstack(rows_S), np.concatenate(rows_g)
        self.du_max = cs.du_max.copy()
        self.z_lo = -np.tile(self.du_max, N)
        self.z_hi = np.tile(self.du_max, N)
        self.rows_full = M.shape[0]
        if prune is False:
            pr = PruneResult(np.ones(M.shape[0], bool), 0, 0.0, False, 0)
        else:
            budget = prune_budget_s if prune_budget_s is not None else (
                DEFAULT_PRUNE_BUDGET_S if prune == "auto" else None)
            pr = prune_rows(M, S, gg, C, self.z_lo, self.z_hi, budget_s=budget)
        keep = pr.keep
        self._M, self._S, self._g = M[keep], S[keep], gg[keep]
        self._Mf, self._Sf, self._gf = M, S, gg
        self.rows = int(keep.sum())
        self.kept_rows = np.flatnonzero(keep)
        self.rows_examined = pr.examined
        self.prune_seconds = pr.seconds
        self.prune_complete = pr.complete
        self.prune_lps = pr.lps
        # x, x_e and a constant 1 for the per-step product
        self._v = np.zeros(2 * n + 1)
        self._v[-1] = 1.0
        self._x_e = None          # the x_e last written into _v (MPC._solve)
        self._qp = self._setup(self._M, self._S, self._g)
        self._qp_full = self._qp if self.rows == self.rows_full else self._setup(M, S, gg)

    # set up -----------------------------------------------------------------------------------
    def _setup(self, M: np.ndarray, S: np.ndarray, g: np.ndarray) -> "_QP":
        """Per-step product and solver workspace for the rows M z <= g - S x."""
        n, nz, r = self.n, self.N * self.m, M.shape[0]
        Cp = self.C
        nC = Cp.n_rows
        # out = [z_hi | g - S x | b_C - A_C x | F0 x + Fe x_e]; T makes all but the first
        # (constant) block from v = [x; x_e; 1] in one product
        T = np.zeros((r + nC + nz, 2 * n + 1))
        T[:r, :n], T[:r, -1] = -S, g
        T[r : r + nC, :n], T[r : r + nC, -1] = -Cp.A, Cp.b
        T[r + nC :, :n], T[r + nC :, n : 2 * n] = self._F0, self._Fe
        out = np.zeros(nz + T.shape[0])
        out[:nz] = self.z_hi
        qp = _QP(T=T, out=out, prod=out[nz:], bu=out[: nz + r], h=out[nz : nz + r],
                 slack=out[nz + r : nz + r + nC], c=out[nz + r + nC :])
        slack = qp.slack
        if nC <= SMALL_C_ROWS:
            # x in C: min(b_C - A_C x) >= -tol. On a few rows the Python min of the list is a
            # third of numpy's reduction (its dispatch costs more than the rows)
            qp.in_C = lambda: min(slack.tolist()) >= -ABS_TOL
        else:
            qp.in_C = lambda: bool(slack.min() >= -ABS_TOL)
        if self.solver == "daqp":
            qp.run = _daqp_runner(self._H, M, g, self.z_lo, self.z_hi, qp)
        else:
            qp.run = _piqp_runner(self._H, M, g, self.z_lo, self.z_hi, qp)
        return qp

    # per step ---------------------------------------------------------------------------------
    def solve(self, x, x_e) -> MPCStep:
        """Solve (18) at state x = (x_m, v) towards equilibrium x_e; status checked, never ignored.

        ``du`` is Delta u_0* of (19) and ``plan`` the N x m sequence; both are NaN unless
        ``solved``. ``in_C`` False means x is outside C: the unpruned problem was solved."""
        x = np.asarray(x, dtype=float)
        x_e = np.asarray(x_e, dtype=float)
        n = self.n
        if x.shape != (n,) or x_e.shape != (n,):
            raise ValueError(f"state and equilibrium must have shape ({n},), got {x.shape}, {x_e.shape}")
        # Python float sums: NaN or inf anywhere makes them non-finite, without numpy warnings
        if not math.isfinite(sum(x.tolist()) + sum(x_e.tolist())):
            _check_finite(x, x_e)
        self._x_e = None          # x_e is written whatever it is (the caller may change it in place) ...
        try:
            z, status, in_C = self._solve_raw(x, x_e)
        finally:
            self._x_e = None      # ... and not taken as known by the next _solve_raw
        if z is None:
            z = np.full(self.N * self.m, np.nan)
            return MPCStep(z[: self.m], False, status, in_C, z.reshape(self.N, self.m))
        return MPCStep(z[: self.m], True, status, in_C, z.reshape(self.N, self.m))

    def _solve_raw(self, x: np.ndarray, x_e: np.ndarray) -> tuple:
        """The solve of (18) as (z, status, in_C), z the stacked plan (N m values, None unless
        solved), for a caller that has made :meth:`solve`'s checks (ControlLoop.step: x of shape
        (n,), finite, and x_e an equilibrium of its target calculator). x_e is written into the
        product's vector only when it is another array than the last one: the target calculator
        hands out one array per equilibrium, never changed."""
        v = self._v
        n = self.n
        v[:n] = x
        if x_e is not self._x_e:
            if x_e.shape != (n,):
                raise ValueError(f"equilibrium must have shape ({n},), got {x_e.shape}")
            if not math.isfinite(sum(x_e.tolist())):
                _check_finite(x, x_e)
            v[n:-1] = x_e
            self._x_e = x_e
        qp = self._qp
        np.dot(qp.T, v, out=qp.prod)
        in_C = qp.in_C()
        if not in_C and qp is not self._qp_full:
            qp = self._qp_full
            np.dot(qp.T, v, out=qp.prod)
        z, status = qp.run()
        return z, status, in_C


def _check_finite(x: np.ndarray, x_e: np.ndarray) -> None:
    """Raise for NaN or infinity (a non-finite sum of finite entries, i.e. overflow, passes)."""
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(x_e))):
        raise ValueError("state or equilibrium contains NaN or infinity: pass the measured state "
                         "x = (x_m, v) and a finite equilibrium x_e")


@dataclass(eq=False)
class _QP:
    """One condensed QP: the per-step product ``T v -> prod`` (``prod`` = ``out`` without its
    constant first block z_hi) and views of ``out`` that the solver reads: ``bu`` = [z_hi; h]
    (DAQP's upper bounds), ``h`` = g - S x (PIQP's h_u), ``slack`` = b_C - A_C x, ``c``."""

    T: np.ndarray
    out: np.ndarray
    prod: np.ndarray
    bu: np.ndarray
    h: np.ndarray
    slack: np.ndarray
    c: np.ndarray
    run: object = None
    in_C: object = None      # () -> whether x is in C, from slack


def _daqp_runner(H, M, g, z_lo, z_hi, qp: _QP):
    """DAQP workspace set up once (H factorised, M R^-1 formed); per step f and the upper bounds
    are written in place and ``update`` refreshes only the LDP vectors."""
    nz = H.shape[0]
    mdl = daqp.Model()
    bl = np.concatenate([z_lo, np.full(M.shape[0], -DAQP_INF)])
    qp.bu[:] = np.concatenate([z_hi, g])        # a feasible placeholder until the first step
    flag, _ = mdl.setup(np.ascontiguousarray(H), np.zeros(nz), np.ascontiguousarray(M).reshape(-1, nz),
                        qp.bu, bl)
    if flag < 0:
        raise RuntimeError(f"DAQP setup failed ({_DAQP_STATUS.get(flag, flag)}): the condensed "
                           "Hessian is not positive definite; check that R is positive definite")
    mdl.settings = {"primal_tol": DAQP_PRIMAL_TOL}
    # DAQP's update skips an array of the wrong length silently: the views are fixed, check once
    assert qp.c.shape == (nz,) and qp.bu.shape == (nz + M.shape[0],)
    c, bu, update, solve = qp.c, qp.bu, mdl.update, mdl.solve

    def run():
        if update(f=c, bupper=bu) < 0:
            return None, "DAQP_UPDATE_FAILED"
        z, _, flag, _ = solve()
        if flag == 1:      # DAQP_EXIT_OPTIMAL; no soft constraints are declared, so 2 cannot occur
            return z, "DAQP_EXIT_OPTIMAL"
        return None, _DAQP_STATUS.get(flag, f"DAQP_EXIT_{flag}")

    run.model = mdl
    return run


def _piqp_runner(H, M, g, z_lo, z_hi, qp: _QP):
    """PIQP dense solver set up once; per step c and h_u are updated (preconditioner reused)."""
    s = piqp.DenseSolver()
    s.settings.verbose = False
    # only vectors change between solves: the setup's preconditioner stays valid
    s.settings.preconditioner_reuse_on_update = True
    # tighter than PIQP's defaults (1e-8 / 1e-9): at those, Delta u_0 was off by up to 7e-6 from
    # the exact optimum on a 2-input case (the objective by 5e-11)
    s.settings.eps_abs = s.settings.eps_duality_gap_abs = PIQP_EPS_ABS
    s.settings.eps_rel = s.settings.eps_duality_gap_rel = PIQP_EPS_REL
    nz = H.shape[0]
    s.setup(np.asfortranarray(H), np.zeros(nz), G=np.asfortranarray(M.reshape(-1, nz)), h_u=g.copy(),
            x_l=z_lo.copy(), x_u=z_hi.copy())
    # PIQP ignores vectors of the wrong length silently: the views are fixed, check once
    assert qp.c.shape == (nz,) and qp.h.shape == (M.shape[0],)
    c, h, update, solve, result, solved = qp.c, qp.h, s.update, s.solve, s.result, piqp.PIQP_SOLVED

    def run():
        update(c=c, h_u=h)
        status = solve()
        if status == solved:
            return np.array(result.x), "PIQP_SOLVED"
        return None, _PIQP_STATUS.get(status, str(status))

    run.model = s
    return run


# offline pruning -------------------------------------------------------------------------------
def prune_rows(M: np.ndarray, S: np.ndarray, g: np.ndarray, C: Polytope, z_lo, z_hi,
               budget_s: float | None = DEFAULT_PRUNE_BUDGET_S) -> PruneResult:
    """Rows of M z + S x_0 <= g implied, for every x_0 in C, by the others and z_lo <= z <= z_hi.

    Removing them leaves the feasible set of (18d) unchanged at every x_0 in C. In order:

    1. rows with a zero normal and g >= 0; exact duplicates (same normalised row, the smallest
       bound is kept);
    2. interval test: max over the z box of M_i z plus the support of C at S_i is <= g_i;
    3. one LP per remaining row, max a_i y over y = (z, x_0) subject to a set R of rows known to
       be facets (Clarkson's method: when the maximiser violates row i, the ray from an interior
       point towards it crosses a facet first, which joins R; rows of C count as candidates too).
       The LPs are warm-started simplex solves on one HiGHS model whose row bounds are switched.
       Without an interior point (a flat feasible set) each row is tested against all others.

    Steps 1-2 take milliseconds to a few tenths of a second and are always done. Step 3 stops
    once ``budget_s`` seconds have passed since the call began (None: no limit), so the call takes
    at most about ``budget_s`` plus one LP; the rows not examined by then are kept, which is always
    sound (more rows describing the same set). A progress line is logged every
    :data:`PROGRESS_EVERY_S` seconds and a summary when the call took longer than that or ran out
    of budget. Returns a :class:`PruneResult`.
    """
    t0 = time.perf_counter()
    M, S, g = np.asarray(M, float), np.asarray(S, float), np.asarray(g, float)
    z_lo, z_hi = np.asarray(z_lo, float), np.asarray(z_hi, float)
    r, nz = M.shape
    keep = np.ones(r, bool)
    if r == 0:
        return PruneResult(keep, 0, time.perf_counter() - t0, True, 0)
    Y = np.hstack([M, S])
    nr = np.linalg.norm(Y, axis=1)
    zero = nr < 1e-12
    keep[zero & (g >= 0)] = False          # 0 <= g: always true; 0 <= g < 0 stays (infeasible)
    live = ~zero
    Yn = np.zeros_like(Y)
    gn = np.zeros_like(g)
    Yn[live] = Y[live] / nr[live, None]
    gn[live] = g[live] / nr[live]
    # 1. duplicates: rows equal after normalisation; the first with the smallest bound is kept
    idx = np.flatnonzero(live)
    if idx.size > 1:
        _, inv = np.unique(np.round(Yn[idx], 12), axis=0, return_inverse=True)
        inv = inv.ravel()
        order = np.lexsort((gn[idx], inv))          # by group, then by bound
        first = np.ones(idx.size, bool)
        first[1:] = inv[order][1:] != inv[order][:-1]
        keep[idx[order[~first]]] = False
    # 2. interval test over the z box and the support of C
    Mn, Sn = Yn[:, :nz], Yn[:, nz:]
    zmax = np.maximum(Mn * z_hi, Mn * z_lo).sum(axis=1)
    excess = zmax + C.support(Sn) - gn
    keep[live & (excess <= PRUNE_TOL)] = False
    cand = np.flatnonzero(keep & live)
    cand = cand[np.argsort(excess[cand], kind="stable")]   # likeliest implied first
    examined_cheap = r - cand.size
    if cand.size == 0:
        return PruneResult(keep, r, time.perf_counter() - t0, True, 0)
    # 3. LPs
    deadline = None if budget_s is None else t0 + float(budget_s)
    if deadline is not None and time.perf_counter() >= deadline:
        return PruneResult(keep, examined_cheap, time.perf_counter() - t0, False, 0)
    lp = _RowLP(Yn[cand], gn[cand], C, z_lo, z_hi)
    done, kept_lp, complete = lp.run(deadline, t0, r, examined_cheap)
    keep[cand[done & ~kept_lp]] = False
    examined = examined_cheap + int(done.sum())
    seconds = time.perf_counter() - t0
    if seconds > PROGRESS_EVERY_S or not complete:
        log.info("MPC row pruning: %d of %d rows kept, %d examined, %d LPs, %.2f s%s", int(keep.sum()), r,
                 examined, lp.lps, seconds, "" if complete else " (budget reached; the rest are kept)")
    return PruneResult(keep, examined, seconds, complete, lp.lps)


class _RowLP:
    """Redundancy LPs over y = (z, x_0): rows A y <= b (candidates first, then C's rows), with the
    z box and C's bounding box (implied by x_0 in C) as variable bounds, so every LP is bounded."""

    def __init__(self, A_cand, b_cand, C: Polytope, z_lo, z_hi):
        self.k = A_cand.shape[0]
        nz, n = z_lo.size, C.dim
        self.nz = nz
        self.A = np.vstack([A_cand, np.hstack([np.zeros((C.n_rows, nz)), C.A])])
        self.b = np.concatenate([b_cand, C.b])
        x_lo, x_hi = C.bounding_box()
        self.lo = np.concatenate([z_lo, x_lo])
        self.hi = np.concatenate([z_hi, x_hi])
        self.lps = 0
        self.y0 = self._interior()
        self.in_R = np.zeros(self.A.shape[0], bool)
        self.lp = _HighsLP.create(self.lo, self.hi) or _LinprogLP(self.lo, self.hi)
        if self.y0 is None:   # sequential: each row against all rows still in
            self.in_R[:] = True
            self.lp.add(self.A, self.b, np.arange(self.A.shape[0]))

    def _interior(self):
        """Chebyshev centre of {A y <= b, bounds} (rows are unit norm); None if the set is flat."""
        A, ny = self.A, self.A.shape[1]
        E = np.eye(ny)
        Ab = np.vstack([A, E, -E])
        bb = np.concatenate([self.b, self.hi, -self.lo])
        res = linprog(np.r_[np.zeros(ny), -1.0], A_ub=np.hstack([Ab, np.ones((Ab.shape[0], 1))]), b_ub=bb,
                      bounds=[(None, None)] * ny + [(None, 1.0)], method="highs")
        self.lps += 1
        if res.status != 0 or res.x[-1] <= 1e-9:
            return None
        return res.x[:ny]

    def run(self, deadline, t0: float, r_total: int, examined0: int):
        """Test the candidates in order; returns (examined mask, kept mask, complete)."""
        k, A, b, lp = self.k, self.A, self.b, self.lp
        done = np.zeros(k, bool)
        kept = np.zeros(k, bool)
        last = time.perf_counter()
        clarkson = self.y0 is not None
        for i in range(k):
            if done[i]:             # found to be a facet by an earlier ray
                continue
            while True:
                now = time.perf_counter()
                if deadline is not None and now >= deadline:
                    return done, kept, False
                if now - last >= PROGRESS_EVERY_S:
                    last = now
                    log.info("MPC row pruning: %d of %d rows examined, %d LPs, %.1f s",
                             examined0 + int(done.sum()), r_total, self.lps, now - t0)
                if not clarkson:
                    lp.set_upper(i, np.inf)
                self.lps += 1
                val, y = lp.maximise(A[i])
                if val <= b[i] + PRUNE_TOL:         # implied: stays out of the LPs
                    self.in_R[i] = False
                    done[i] = True
                    break
                if not clarkson or y is None:      # not implied (or the LP failed): keep
                    if not clarkson:
                        lp.set_upper(i, b[i])
                    kept[i] = done[i] = True
                    break
                hits = self._ray(y)
                new = np.flatnonzero(hits & ~self.in_R)
                if new.size == 0:                  # cannot happen in exact arithmetic: keep
                    new = np.array([i])
                    hits[i] = True
                lp.add(A, b, new)
                self.in_R[new] = True
                fac = new[new < k]
                kept[fac] = done[fac] = True
                if hits[i]:
                    break
        return done, kept, True

    def _ray(self, y: np.ndarray) -> np.ndarray:
        """Rows first crossed on the segment from the interior point to y (ties: all of them)."""
        d = y - self.y0
        ad = self.A @ d
        slack = self.b - self.A @ self.y0
        t = np.full(ad.size, np.inf)
        pos = ad > 1e-14
        t[pos] = slack[pos] / ad[pos]
        tmin = t.min()
        if not np.isfinite(tmin):
            return np.zeros(ad.size, bool)
        return t <= tmin + 1e-9


class _LinprogLP:
    """The LPs with scipy's linprog (a fresh HiGHS solve each time): the fallback backend."""

    def __init__(self, lo, hi):
        self.bounds = list(zip(lo, hi))
        self.rows, self.A, self.ub = [], {}, {}

    def add(self, A, b, idx):
        for j in idx:
            j = int(j)
            self.rows.append(j)
            self.A[j], self.ub[j] = A[j], float(b[j])

    def set_upper(self, j, value):
        self.ub[int(j)] = float(value)

    def maximise(self, a):
        act = [j for j in self.rows if np.isfinite(self.ub[j])]
        A_ub = np.array([self.A[j] for j in act]).reshape(len(act), a.size) if act else None
        b_ub = np.array([self.ub[j] for j in act]) if act else None
        res = linprog(-a, A_ub=A_ub, b_ub=b_ub, bounds=self.bounds, method="highs")
        if res.status != 0:
            return np.inf, None
        return float(-res.fun), res.x


class _HighsLP:
    """One HiGHS model for all redundancy LPs: rows are added as they join the set and switched
    off with an infinite bound, the objective changes, and each LP is a simplex solve warm-started
    from the previous basis (a fresh ``linprog`` costs about 1.6 ms of set-up alone). Uses scipy's
    bundled HiGHS bindings (``scipy.optimize._highspy``, private): :meth:`create` returns None
    when they are missing or have changed, and ``linprog`` is used instead."""

    def __init__(self, h, core, n_cols: int):
        self.h, self.core = h, core
        self.inf = core.kHighsInf
        self.cols = np.arange(n_cols, dtype=np.int32)
        self.pos: dict[int, int] = {}     # our row index -> HiGHS row index

    @classmethod
    def create(cls, lo, hi):
        try:
            import scipy.optimize._highspy._core as core

            h = core._Highs()
            for opt, val in (("output_flag", False), ("presolve", "off"),
                             ("primal_feasibility_tolerance", 1e-9), ("dual_feasibility_tolerance", 1e-9)):
                if h.setOptionValue(opt, val) == core.HighsStatus.kError:
                    return None
            inf = core.kHighsInf
            n = len(lo)
            lo = np.where(np.isfinite(lo), lo, -inf).astype(float)
            hi = np.where(np.isfinite(hi), hi, inf).astype(float)
            empty_i, empty_v = np.zeros(0, np.int32), np.zeros(0)
            if h.addCols(n, np.zeros(n), lo, hi, 0, np.zeros(n, np.int32), empty_i, empty_v) == core.HighsStatus.kError:
                return None
        except (ImportError, AttributeError, TypeError):   # bindings missing or changed
            return None
        return cls(h, core, n)

    def add(self, A, b, idx):
        h, inf = self.h, self.inf
        for j in idx:
            j = int(j)
            row = A[j]
            nzi = np.flatnonzero(row).astype(np.int32)
            self.pos[j] = len(self.pos)
            h.addRow(-inf, float(b[j]), nzi.size, nzi, row[nzi].astype(float))

    def set_upper(self, j, value):
        self.h.changeRowBounds(self.pos[int(j)], -self.inf, float(value) if np.isfinite(value) else self.inf)

    def maximise(self, a):
        h, core = self.h, self.core
        h.changeColsCost(self.cols.size, self.cols, -a)
        if h.run() == core.HighsStatus.kError or h.getModelStatus() != core.HighsModelStatus.kOptimal:
            return np.inf, None
        y = np.array(h.getSolution().col_value)
        return float(a @ y), y
