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
decrease of Theorem 2) is not enforced. :func:`.terminal.terminal_ingredients` computes the Remark 1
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
removed (see :func:`.prune.prune_rows`: duplicates and an interval test first, then LPs, within a time
budget; rows not examined in time are kept, which is always sound). At run time a state outside
C (the robust guarantee already lost) is solved with the unpruned rows, so that the answer is the
paper's problem, infeasibility included.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import NamedTuple

import daqp
import numpy as np
import piqp

from ..constraints import ConstraintSet
from ..model import lqr
from ..rci.steps import admissible_inputs
from ..sets.base import ABS_TOL
from ..sets.polytope import Polytope
from ..solvers import DAQP_INF, DAQP_PRIMAL_TOL, DAQP_STATUS, PIQP_STATUS, QPSolver, piqp_dense
from .prune import DEFAULT_PRUNE_BUDGET_S, PruneResult, prune_rows

__all__ = ["MPC", "MPCStep"]

log = logging.getLogger(__name__)

#: up to this many rows of C, whether x is in C is checked on a Python list (MPC.solve)
SMALL_C_ROWS = 64


class MPCStep(NamedTuple):
    """One solve: the first step change, the status, whether x was in C, the whole plan (a
    named tuple: built on every step)."""

    du: np.ndarray
    solved: bool
    status: str
    in_C: bool
    plan: np.ndarray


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
                 prune_budget_s: float | None = None, solver: QPSolver | str = QPSolver.DAQP):
        solver = QPSolver.parse(solver)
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
        if self.solver is QPSolver.DAQP:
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
            z, status, in_C = self.solve_raw(x, x_e)
        finally:
            self._x_e = None      # ... and not taken as known by the next solve_raw
        if z is None:
            z = np.full(self.N * self.m, np.nan)
            return MPCStep(z[: self.m], False, status, in_C, z.reshape(self.N, self.m))
        return MPCStep(z[: self.m], True, status, in_C, z.reshape(self.N, self.m))

    def solve_raw(self, x: np.ndarray, x_e: np.ndarray) -> tuple:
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
        raise RuntimeError(f"DAQP setup failed ({DAQP_STATUS.get(flag, flag)}): the condensed "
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
        return None, DAQP_STATUS.get(flag, f"DAQP_EXIT_{flag}")

    run.model = mdl
    return run


def _piqp_runner(H, M, g, z_lo, z_hi, qp: _QP):
    """PIQP dense solver set up once; per step c and h_u are updated (preconditioner reused)."""
    s = piqp_dense()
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
        return None, PIQP_STATUS.get(status, str(status))

    run.model = s
    return run
