"""Issue 19: the implicit C searches its policy (detuned gains, then a disturbance-response LP), says
"no certificate found" instead of "C is empty" when it proves nothing, and Algorithm 1 stops on a
failure that shrinking Delta U cannot cure; K is reduced without qhull in high dimension."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest

from controller_node.core.model import lqr
from controller_node.core.negotiation import Declaration, ErrorSetAnswer, NegotiationError, Outcome, negotiate
from controller_node.core.rci.planner import RCIPlanner
from controller_node.core.rci.result import RCIBudget
from controller_node.core.rci.tube import implicit_rci
from controller_node.core.rci.tube_certificate import certify_implicit
from controller_node.core.rci.tube_gain import describe_row, relative_room, search_gain, sigma_inf
from controller_node.core.sets.lifted import LiftedSet
from controller_node.core.sets.lp import LPCount
from controller_node.core.sets import hull
from controller_node.core.sets.polytope import Polytope
from helpers import random_cs


def _mpc_gain_room(cs, Q, R) -> float:
    _, K = lqr(cs.model, np.diag(Q), np.diag(R))
    return relative_room(cs, sigma_inf(cs, -K), LPCount())[0]


def test_detuned_gain_certifies_where_the_mpc_gain_has_no_room():
    cs, Q, R, _ = random_cs(17, 3, 2, True, w_frac=0.4, du=0.1)
    assert _mpc_gain_room(cs, Q, R) < 0          # the fixed tube of the MPC weights is empty
    res = implicit_rci(cs, Q, R, progress=False)
    assert res.certified and not res.empty
    _, K = lqr(cs.model, np.diag(Q), np.diag(R))
    assert not np.allclose(res.C.policy.gain, -K)     # another gain
    assert res.C.policy.w_gain is None
    assert "R x 10^" in res.note and "leaves no room" in res.note
    # the certificate is independent of the search: it holds for the declared W, and fails for a
    # W twice as large (it could fail)
    assert certify_implicit(cs, res.C).margin >= -1e-10
    big = replace(cs, W_x=type(cs.W_x)(cs.W_x.center, 2.0 * cs.W_x.half))
    assert certify_implicit(big, res.C).margin < -1e-6


def test_response_lp_certifies_where_no_gain_has_room():
    cs, Q, R, _ = random_cs(21, 2, 2, True, w_frac=0.6)
    choice = search_gain(cs, np.diag(Q), np.diag(R), time.perf_counter() + 5, LPCount())
    assert choice.searched and choice.rel_room < 0      # no gain of the family has room
    res = implicit_rci(cs, Q, R, progress=False)
    assert res.certified
    pol = res.C.policy
    assert pol.w_gain is not None and np.any(pol.w_gain) and "disturbance corrections" in res.note
    # the corrections are what makes it invariant: without them, or scaled down, the certificate fails
    assert certify_implicit(cs, res.C).margin >= -1e-10
    for wg in (None, 0.8 * pol.w_gain):
        C2 = LiftedSet(res.C.A_x, res.C.A_z, res.C.b, replace(pol, w_gain=wg))
        assert certify_implicit(cs, C2).margin < -1e-4


def test_rows_are_named():
    cs, Q, R, _ = random_cs(21, 2, 2, True, w_frac=0.6)
    names = {describe_row(cs, r) for r in range(cs.K.n_rows)}
    assert any(s.startswith("Delta u of") for s in names)
    assert any(s.startswith("output y[") or s.startswith("output y") for s in names)
    assert any(s.startswith("command") for s in names)


def test_no_certificate_is_not_called_empty():
    cs, Q, R, _ = random_cs(21, 2, 2, True, w_frac=5.0)     # a W no policy can absorb
    res = implicit_rci(cs, Q, R, progress=False)
    assert res.empty and not res.proven_empty and res.blocking is not None
    assert res.blocking.ratio > 1 and "no certificate found" in res.note and "C is empty" not in res.note


class LinearPort:
    """An actuator whose W_x is ``gain`` times Delta U (as every linear actuator's is)."""

    def __init__(self, cs, gain: float):
        self.cs, self.gain = cs, gain
        self.asked: list[np.ndarray] = []

    def declare(self):
        m = self.cs.model.m
        return Declaration(-np.ones(m), np.ones(m))

    def error_sets(self, du_max, ts, A_p, B_p, intersample=None):
        self.asked.append(np.array(du_max))
        n_p = self.cs.model.n - self.cs.model.m
        return ErrorSetAnswer(np.full(n_p, self.gain * float(np.max(du_max))), np.zeros(self.cs.model.m))


def test_negotiation_stops_when_shrinking_cannot_help():
    cs, Q, R, _ = random_cs(21, 2, 2, True)
    port = LinearPort(cs, 8.0)
    with pytest.raises(NegotiationError) as ei:
        negotiate(port, cs.model, du_bar=np.full(2, 0.3), limits=cs.limits, max_rounds=12,
                  rci=RCIPlanner("implicit", Q, R, RCIBudget(max_seconds=120), progress=False))
    err = ei.value
    assert err.outcome is Outcome.NO_CERTIFICATE
    assert "shrinking Delta U cannot cure" in str(err) and "C is empty" not in str(err)
    # the second round shows that W scales with Delta U; the first already showed that the rows
    # whose bounds scale too (|Delta u| <= du_max) have no room with the best policy found
    assert len(port.asked) == 2 and len(err.attempts) == 2
    assert err.attempts[-1].blocking.limit < 0 and "whose bounds scale too" in str(err)


def test_negotiation_shrinks_when_it_helps():
    """A failure that a smaller Delta U can cure (the scaling rows alone have room) is not stopped
    early: Delta U shrinks until the set fits. (A generous budget: the outcome must not depend on
    the machine's load.)"""
    cs, Q, R, _ = random_cs(21, 2, 2, True)
    port = LinearPort(cs, 1.0)
    neg = negotiate(port, cs.model, du_bar=np.full(2, 0.3), limits=cs.limits, max_rounds=12,
                    rci=RCIPlanner("implicit", Q, R, RCIBudget(max_seconds=120), progress=False))
    assert neg.rci.certified
    outcomes = [a.outcome for a in neg.attempts]
    assert outcomes[-1] is Outcome.ACCEPTED and len(outcomes) >= 2
    assert all(o is Outcome.NO_CERTIFICATE for o in outcomes[:-1])
    assert all(a.blocking.limit > 0 for a in neg.attempts[:-1])     # shrinking could help, and did


def test_reduction_above_qhull_dimension_is_exact_and_fast():
    """Above QHULL_MAX_DIM the reduction is one LP per row (qhull's vertex enumeration of K in
    R^18 took 45 s and 1.1 GB): a box in R^18 with planted redundant rows comes back as the box."""
    d = 18
    rng = np.random.default_rng(0)
    I = np.eye(d)
    # redundant: random rows whose bound exceeds the box's support along them
    R_ = rng.normal(size=(30, d))
    bR = np.abs(R_).sum(axis=1) * 1.5
    A = np.vstack([I, -I, R_])
    b = np.r_[np.ones(2 * d), bR]
    # qhull (which enumerates vertices: 2^18 of them here) is not run at all above QHULL_MAX_DIM
    assert hull.qhull_reduce(A, b, (np.zeros(d), 1.0)) is None
    P = Polytope.from_halfspaces(A, b).reduce()
    assert P.n_rows == 2 * d
    assert np.allclose(np.sort(np.abs(P.A).max(axis=1)), 1.0)
