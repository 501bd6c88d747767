"""Remark 1: terminal weight, terminal controller, positively invariant terminal set X_N and the
horizon that Assumption 1 (item 4) needs, for a given equilibrium.

The MPC (:mod:`.mpc`) uses X_N = C, which (18d) already implies, because its QP is set
up once while the reference moves the equilibrium; this module computes the paper's ingredients
for a fixed equilibrium, to report the horizon they would need.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..constraints import ConstraintSet
from ..model import lqr
from ..rci.steps import admissible_inputs, project_inputs
from ..sets.base import PolytopeError
from ..sets.polytope import Polytope

__all__ = ["TerminalIngredients", "terminal_ingredients"]


@dataclass(frozen=True, eq=False)
class TerminalIngredients:
    """Remark 1: terminal weight P, terminal controller Delta u = -K (x - x_e), PI set X_N, and the
    smallest horizon whose backward reachable set of X_N covers C (None if none up to the cap)."""

    P: np.ndarray
    K: np.ndarray
    X_N: Polytope
    N_required: int | None
    x_e: np.ndarray


def terminal_ingredients(
    cs: ConstraintSet, C: Polytope, Q, R, x_e=None, max_iter: int = 200, max_horizon: int = 60
) -> TerminalIngredients:
    """Remark 1, steps 1-3, for the equilibrium x_e (default the origin).

    1. P, K from the discrete algebraic Riccati equation of (A, B, Q, R): item 3 of Assumption 1
       holds with equality for Delta u = -K x.
    2. X_N: the maximal positive invariant set of x+ = A x - B K (x - x_e) inside
       {x : -K (x - x_e) in C_Delta_u(x)}, so items 1 and 2 hold.
    3. N_required: the smallest N whose N-step backward reachable set of X_N under
       Delta u in C_Delta_u(x) covers C (item 4).
    """
    mdl = cs.model
    n = mdl.n
    Q = np.diag(np.asarray(Q, float)) if np.ndim(Q) == 1 else np.asarray(Q, float)
    R = np.diag(np.asarray(R, float)) if np.ndim(R) == 1 else np.asarray(R, float)
    x_e = np.zeros(n) if x_e is None else np.asarray(x_e, float).reshape(n)
    P, K = lqr(mdl, Q, R)
    L = admissible_inputs(cs, C)
    Gx, Gu = L.A[:, :n], L.A[:, n:]
    A_cl = mdl.A - mdl.B @ K
    d = mdl.B @ K @ x_e                       # x+ = A_cl x + d
    O = Polytope.from_halfspaces(Gx - Gu @ K, L.b - Gu @ K @ x_e).reduce()
    for _ in range(max_iter):
        pre = Polytope.from_halfspaces(O.A @ A_cl, O.b - O.A @ d)
        On = (O & pre)
        if On.is_empty():
            raise PolytopeError("terminal set is empty: the equilibrium is not inside C_Delta_u's domain")
        if O <= On:
            O = On
            break
        O = On
    else:
        raise PolytopeError("terminal PI set did not converge")
    # backward reachable sets of X_N inside C
    Rj = O
    N_req = None
    for j in range(0, max_horizon + 1):
        if C <= Rj:
            N_req = j
            break
        A_l = np.vstack([L.A, np.hstack([Rj.A @ mdl.A, Rj.A @ mdl.B])])
        b_l = np.concatenate([L.b, Rj.b])
        Rj = project_inputs(A_l, b_l, n, None)
        Rj = Polytope.from_halfspaces(np.vstack([Rj.A, C.A]), np.concatenate([Rj.b, C.b])).reduce()
    return TerminalIngredients(P, K, O, N_req, x_e)
