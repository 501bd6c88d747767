"""The transition sets of a switch from one agreed contract to another: where it is safe.

After a switch from contract i (Delta U_i) to contract j (Delta U_j) at instant k0, the prediction
error at k0 + s is bounded by the transition bounds W^(s) of the actuator
(declared by the actuator for each sample after the switch), not yet by W_j: the error still remembers the
larger steps before k0. With a dwell D after which W^(s) <= W^(D) for every s >= D (they decrease
in s for a switch to a smaller Delta U), let

    C_D = a certified RCI set of (17) for Delta U_j and the error sets W^(D)          (it holds for s >= D)
    T_D = C_D,
    T_s = proj_x {(x, Delta u) in K_j^(s) : A x + B Delta u in T_{s+1} ~ B_w W_x^(s)},   s = D-1, ..., 0,

where K_j^(s) is the constraint set (17) for Delta U_j with the input-error tightening W_u^(s).

**Claim.** If the state at the switch instant lies in T_0, then choosing at step s any Delta u with
(x, Delta u) in K_j^(s) and A x + B Delta u in T_{s+1} ~ B_w W_x^(s) (one exists: that is the
definition of T_s) keeps every constraint of (17) at every sample and brings the state into C_D at
s = D, where contract j's robust controller takes over. **Proof.** By induction on s: x(k0 + s) in
T_s gives such a Delta u; it satisfies the constraints (K_j^(s) is (17) with the tightening of
W_u^(s), which bounds the true input error at step s); the successor is A x + B Delta u + B_w w
with w in W_x^(s) (the bound at s samples after the switch), which lies in T_{s+1} because
A x + B Delta u lies in T_{s+1} ~ B_w W_x^(s). At s = D the state is in C_D, which is robustly
invariant for W^(D), and W^(s) <= W^(D) for every later s. []

:func:`transition_sets` builds T_0 .. T_D for given bounds; the switching design
(:mod:`controller_node.design.switching`) switches only from T_0, and the tests check the claim
against the true cascade.
"""

from __future__ import annotations

import numpy as np

from ..constraints import Limits, constraint_set
from ..model import IncrementalModel
from ..sets.polytope import Box, Polytope
from .steps import lift, project_inputs

__all__ = ["transition_sets"]


def transition_sets(model: IncrementalModel, limits: Limits, du_to, W_x_seq, W_u_seq, C_end: Polytope,
                    lifted: list | None = None) -> list[Polytope]:
    """T_0, ..., T_D (module docstring) for the transition bounds ``W_x_seq[s]``, ``W_u_seq[s]``,
    s = 0 .. D-1, ending in ``C_end`` (= T_D, robustly invariant for the bounds from D on).
    An empty T_s makes every earlier one empty: no safe switch with this dwell. ``lifted``, if
    given, is filled with the (A, b) over (x, Delta u) that T_s is the projection of (the
    admissible steps at s), s = 0 .. D-1 (None where T_{s+1} is empty)."""
    W_x_seq, W_u_seq = np.atleast_2d(np.asarray(W_x_seq, float)), np.atleast_2d(np.asarray(W_u_seq, float))
    if W_x_seq.shape[0] != W_u_seq.shape[0]:
        raise ValueError("W_x_seq and W_u_seq need the same number of steps")
    n = model.A.shape[0]
    sets = [C_end]
    for s in range(W_x_seq.shape[0] - 1, -1, -1):
        nxt = sets[0]
        if nxt.is_empty():
            sets.insert(0, Polytope.empty(n))
            if lifted is not None:
                lifted.insert(0, None)
            continue
        cs = constraint_set(model, limits, du_to, W_x_seq[s], W_u_seq[s])
        A, b = lift(cs, nxt, Box.symmetric(W_x_seq[s]))
        if lifted is not None:
            lifted.insert(0, (A, b))
        T = project_inputs(A, b, n, None).reduce()
        sets.insert(0, T)
    return sets
