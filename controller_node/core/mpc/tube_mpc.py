"""The MPC (18)-(19) over a lifted (implicit) RCI set: the decision variables are the offsets of
the tube policy that built the set, and the one lifted constraint replaces (18d)-(18e)
(:class:`TubeMPC`'s docstring says where and why this deviates from the paper).
"""

from __future__ import annotations

import daqp
import numpy as np
import piqp

from ..constraints import ConstraintSet
from ..model import lqr
from ..rci.result import RCIResult
from ..solvers import DAQP_INF, DAQP_PRIMAL_TOL, DAQP_STATUS, PIQP_STATUS, QPSolver, piqp_dense
from .mpc import MPCStep

__all__ = ["TubeMPC"]

#: PIQP answers are accepted as "inside C" when the lifted rows hold to this (distance units).
FEAS_TOL = 1e-7
#: weight of the violation in the soft fallback outside C
SOFT_WEIGHT = 1e6
class TubeMPC:
    """The MPC (18)-(19) over an implicit RCI set, on DAQP (default) or PIQP, set up once.

        min  sum_{h<N'} (s_h - x_e)' Q (s_h - x_e) + Delta u_h' R Delta u_h + (s_N' - x_e)' P (s_N' - x_e)
        s.t. s_{h+1} = A s_h + B Delta u_h,  s_0 = x(k)                                (18b)-(18c)
             Delta u_h = F s_h + c_h,  z = (c_0 .. c_{N_t-1}),  c_h = c_tail for h >= N_t
             A_x x(k) + A_z z <= b                                                     (18d)-(18e)
        u(k) = v(k) + Delta u_0*                                                       (19)

    Deviations from (18), and why. (18d)-(18e) are replaced by the one lifted constraint: where it
    holds, the tube policy with this z keeps (x, Delta u) in K and the true successor in C for
    every disturbance (what (18d) asks of Delta u_0), and the nominal prediction s_h of (18b) meets
    the tightened constraints all along. For h >= 1 it differs from (18d): the nominal (s_h,
    Delta u_h) must lie in K tightened by the disturbance response under F (sigma_h of the
    construction), not Delta u_h in C_Delta_u(s_h). The decision variables
    are the offsets c_h of the tube policy, not the Delta u_h themselves (the map between the two is
    invertible, so the cost (18a) is unchanged; only the constraint set differs): this is the
    parametrisation of Chisci, Rossiter, Zappa (2001). There is no separate X_N: the terminal set S
    of the construction plays its role (x_N' lies in S for the nominal prediction), and it is
    built around the fixed equilibrium xbar, not the reference's x_e. Feasibility at every x(k) in C
    (Theorem 1) holds by the shift argument; the Lyapunov decrease of Assumption 1 item 3 is not
    enforced, as in :class:`controller_node.core.mpc.mpc.MPC`. P is the Riccati solution of (A, B, Q, R).

    The prediction spans N' = max(N, N_t) steps (z carries N_t of them; a shorter N would leave
    c_h without cost), so ``N`` (the attribute) is N'. ``rows`` are the lifted rows, ``rows_full``
    the rows before redundancy removal.

    ``solver``: ``"daqp"`` (default: a dual active-set workspace set up once with the Hessian
    factorised, each step starting from the previous working set; 3-10 times faster here than
    PIQP, see benchmarks/bench_implicit.py) or ``"piqp"`` (dense interior point). H > 0 makes the
    optimum unique; both give the same Delta u_0 (to 1e-7 in the tests).

    Outside C (the hard QP infeasible, in_C False) a soft problem is solved (on PIQP for either
    solver): the lifted rows relaxed by one common slack with weight ``SOFT_WEIGHT`` and the step
    kept in Delta U by bounds on c_0. Its Delta u is in Delta U but comes with ``solved=False``, as
    :class:`MPC` reports every unsolved problem; the caller (``ControlLoop``) does not act on it.
    """

    def __init__(self, cs: ConstraintSet, result: RCIResult, Q, R, N: int | None = None,
                 solver: QPSolver | str = QPSolver.DAQP):
        self.solver = solver = QPSolver.parse(solver)
        C = result.C
        if result.empty or not C.is_lifted or C.policy is None:
            raise ValueError("TubeMPC needs a non-empty implicit RCI result (implicit_rci)")
        mdl = cs.model
        n, m = mdl.n, mdl.m
        pol = C.policy
        Nt = pol.horizon
        if N is not None and (isinstance(N, bool) or int(N) != N or N < 1):
            raise ValueError(f"N must be a positive integer or None, got {N!r}")
        Np = Nt if N is None else max(int(N), Nt)
        self.n, self.m, self.N = n, m, Np
        self.C = C
        self.du_max = cs.du_max.copy()
        self.rows = C.n_rows
        self.rows_full = pol.rows_unpruned
        #: no offline pruning of the MPC's rows here (the lifted rows were pruned when C was built)
        self.prune_seconds: float | None = None
        self.policy = pol
        Qm = np.diag(np.asarray(Q, float)) if np.ndim(Q) == 1 else np.asarray(Q, float)
        Rm = np.diag(np.asarray(R, float)) if np.ndim(R) == 1 else np.asarray(R, float)
        P, _ = lqr(mdl, Qm, Rm)
        self.P = P
        F, Phi, B = pol.gain, mdl.A + mdl.B @ pol.gain, mdl.B
        nz = Nt * m
        # s_h = Sx x + Sz z + sc, Delta u_h = F s_h + c_h = Dx x + Dz z + dc
        Sx, Sz, sc = np.eye(n), np.zeros((n, nz)), np.zeros(n)
        Hq = np.zeros((nz, nz))
        Lx = np.zeros((nz, n))
        Le = np.zeros((nz, n))
        l0 = np.zeros(nz)
        self._Dx, self._Dz, self._dc = [], [], []
        for h in range(Np + 1):
            Qh = P if h == Np else Qm
            Hq += Sz.T @ Qh @ Sz
            Lx += Sz.T @ Qh @ Sx
            Le -= Sz.T @ Qh
            l0 += Sz.T @ Qh @ sc
            if h == Np:
                break
            Ez = np.zeros((m, nz))
            ec = np.zeros(m)
            if h < Nt:
                Ez[:, h * m:(h + 1) * m] = np.eye(m)
            else:
                ec = pol.c_tail
            Dx, Dz, dc = F @ Sx, F @ Sz + Ez, F @ sc + ec
            self._Dx.append(Dx)
            self._Dz.append(Dz)
            self._dc.append(dc)
            Hq += Dz.T @ Rm @ Dz
            Lx += Dz.T @ Rm @ Dx
            l0 += Dz.T @ Rm @ dc
            Sx, Sz, sc = Phi @ Sx, Phi @ Sz + B @ Ez, Phi @ sc + B @ ec
        self._H = (Hq + Hq.T)            # PIQP: 0.5 z' H z with H = 2 Hq
        self._L = 2.0 * np.hstack([Lx, Le])
        self._l0 = 2.0 * l0
        self._Dx, self._Dz, self._dc = np.array(self._Dx), np.array(self._Dz), np.array(self._dc)
        self._Ax, self._Az, self._b = C.A_x, C.A_z, C.b
        self.nz = nz
        self._solver = self._daqp = None
        if solver is QPSolver.DAQP:
            d = daqp.Model()
            flag, _ = d.setup(np.ascontiguousarray(self._H), np.zeros(nz), np.ascontiguousarray(self._Az),
                              self._b.copy(), np.full(self._b.size, -DAQP_INF))
            if flag < 0:
                raise RuntimeError(f"DAQP setup failed ({DAQP_STATUS.get(flag, flag)}): the condensed "
                                   "Hessian is not positive definite; check that R is positive definite")
            d.settings = {"primal_tol": DAQP_PRIMAL_TOL}
            self._daqp = d
        else:
            s = piqp_dense()
            s.setup(np.asfortranarray(self._H), np.zeros(nz), G=np.asfortranarray(self._Az), h_u=self._b.copy())
            self._solver = s
        self._soft = None

    def _setup_soft(self):
        nz = self.nz
        Hs = np.zeros((nz + 1, nz + 1))
        Hs[:nz, :nz] = self._H
        Hs[nz, nz] = 2.0
        G = np.hstack([self._Az, -np.ones((self._Az.shape[0], 1))])
        s = piqp_dense()
        lo, hi = np.full(nz + 1, -np.inf), np.full(nz + 1, np.inf)
        lo[nz] = 0.0
        s.setup(np.asfortranarray(Hs), np.zeros(nz + 1), G=np.asfortranarray(G), h_u=self._b.copy(),
                x_l=lo, x_u=hi)
        self._soft = s

    def _plan(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        return self._Dx @ x + self._Dz @ z + self._dc

    def solve(self, x, x_e) -> MPCStep:
        """Solve (18) at state x = (x_m, v) towards the equilibrium x_e; status checked, never ignored."""
        x = np.asarray(x, dtype=float)
        x_e = np.asarray(x_e, dtype=float)
        if x.shape != (self.n,) or x_e.shape != (self.n,):
            raise ValueError(f"state and equilibrium must have shape ({self.n},), got {x.shape}, {x_e.shape}")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(x_e))):
            raise ValueError("state or equilibrium contains NaN or infinity")
        c = self._L @ np.concatenate([x, x_e]) + self._l0
        h = self._b - self._Ax @ x
        # PIQP and DAQP ignore vectors of the wrong length (a message on stderr at most)
        assert c.shape == (self.nz,) and h.shape == (self._Az.shape[0],)
        if self._daqp is not None:
            z, infeasible = None, False
            if self._daqp.update(f=c, bupper=h) < 0:
                name = "DAQP_UPDATE_FAILED"
            else:
                zz, _, flag, _ = self._daqp.solve()
                name = DAQP_STATUS.get(flag, f"DAQP_EXIT_{flag}")
                infeasible = flag == -1
                if flag == 1:      # no soft constraints are declared, so 2 cannot occur
                    z = np.asarray(zz, float)
        else:
            self._solver.update(c=c, h_u=h)
            status = self._solver.solve()
            name = PIQP_STATUS.get(status, str(status))
            infeasible = status == piqp.PIQP_PRIMAL_INFEASIBLE
            z = np.array(self._solver.result.x) if status == piqp.PIQP_SOLVED else None
        if z is not None:
            if z.shape == (self.nz,) and np.max(self._Az @ z - h, initial=-np.inf) <= FEAS_TOL:
                plan = self._plan(x, z)
                du = np.clip(plan[0], -self.du_max, self.du_max)
                return MPCStep(du, True, name, True, plan)
            name += "_INACCURATE"
        in_C = False if infeasible else self.C.contains(x)
        return self._solve_soft(x, c, h, in_C, name)

    def solve_raw(self, x: np.ndarray, x_e: np.ndarray) -> tuple:
        """:meth:`solve` as (z, status, in_C) with z the stacked plan (N m values, None unless
        solved), the form :meth:`controller_node.core.mpc.mpc.MPC.solve_raw` has (the loop's way in)."""
        st = self.solve(x, x_e)
        return (st.plan.ravel() if st.solved else None), st.status, st.in_C

    def _solve_soft(self, x, c, h, in_C: bool, hard_status: str) -> MPCStep:
        if self._soft is None:
            self._setup_soft()
        nz, m = self.nz, self.m
        lo, hi = np.full(nz + 1, -np.inf), np.full(nz + 1, np.inf)
        lo[nz] = 0.0
        Fx = self.policy.gain @ x
        lo[:m], hi[:m] = -self.du_max - Fx, self.du_max - Fx
        cs_ = np.r_[c, SOFT_WEIGHT]
        assert cs_.shape == (nz + 1,) and h.shape == (self._Az.shape[0],) and lo.shape == (nz + 1,)
        self._soft.update(c=cs_, h_u=h, x_l=lo, x_u=hi)
        status = self._soft.solve()
        name = f"{hard_status}; soft {PIQP_STATUS.get(status, str(status))}"
        if status == piqp.PIQP_SOLVED:
            z = np.array(self._soft.result.x)[:nz]
            plan = self._plan(x, z)
            du = np.clip(plan[0], -self.du_max, self.du_max)
            return MPCStep(du, False, name, in_C, plan)
        plan = np.full((self.N, m), np.nan)
        return MPCStep(plan[0].copy(), False, name, in_C, plan)
