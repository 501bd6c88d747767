"""Algorithm 1 over the abstract port: decreasing sequence, bisection, equilibrium requirement."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import ACTUATOR, CASE

from actuator_node.core.port import LocalActuatorPort
from actuator_node.files import load_actuator
from controller_node.core.negotiation import (
    Declaration,
    ErrorSetAnswer,
    NegotiationError,
    negotiate,
)
from controller_node.design.case import load_case

case = load_case(CASE)
model = case.plant.sampled(case.ts).incremental()
deg = np.deg2rad


def port():
    return LocalActuatorPort(load_actuator(ACTUATOR))


def test_accepts_first_feasible_contract():
    p = port()
    res = negotiate(p, model, case.y_max, case.u_max, [deg(0.3)])
    assert len(res.attempts) == 1 and res.attempts[0].accepted
    assert not res.rci.empty and res.rci.certified
    np.testing.assert_allclose(res.contract.W_x, [0.0178, 0.0240], rtol=0.01)
    assert p.requests == 1


def test_decreasing_sequence_shrinks_until_feasible():
    # 8 degrees per step: error sets too large for the slip limits; halve until acceptable
    res = negotiate(port(), model, case.y_max, case.u_max, [deg(8.0)], strategy="decreasing", factor=0.5)
    dus = [a.du_max[0] for a in res.attempts]
    assert all(a > b for a, b in zip(dus, dus[1:]))
    assert not any(a.accepted for a in res.attempts[:-1]) and res.attempts[-1].accepted
    assert len(res.attempts) >= 2


def test_equilibrium_requirement_and_bisection_finds_largest_du():
    need = 0.25  # rad/s yaw rate must stay reachable, both signs
    res = negotiate(port(), model, case.y_max, case.u_max, [deg(2.0)], strategy="bisection",
                    equilibria=(1, -need, need), max_rounds=20, rel_tol=0.01)
    e = model.equilibrium(1, 1.0)
    assert res.rci.C.max_along(e) >= need
    du = res.contract.du_max[0]
    # 0.25 rad/s lies between the 0.4 and 0.5 degree contracts (0.254, 0.246)
    assert deg(0.4) <= du <= deg(0.5)


def test_bisection_bracket_is_tight():
    need = 0.25
    res = negotiate(port(), model, case.y_max, case.u_max, [deg(2.0)], strategy="bisection",
                    equilibria=(1, -need, need), max_rounds=30, rel_tol=0.005)
    du = res.contract.du_max[0]
    with pytest.raises(NegotiationError):
        negotiate(port(), model, case.y_max, case.u_max, [du + deg(2.0) * 0.01], equilibria=(1, -need, need),
                  max_rounds=1)


def test_no_contract_raises_clearly():
    with pytest.raises(NegotiationError, match="no acceptable contract"):
        negotiate(port(), model, case.y_max, case.u_max, [deg(8.0)], max_rounds=2)


class BadPort:
    def declare(self):
        return Declaration(np.array([-0.5]), np.array([0.5]))

    def error_sets(self, du_max, ts, A_p, B_p):
        return ErrorSetAnswer(np.array([0.01]), np.array([0.001]))  # wrong length W_x


def test_malformed_answer_rejected():
    with pytest.raises(NegotiationError, match="W_x of size 1"):
        negotiate(BadPort(), model, case.y_max, case.u_max, [deg(0.3)])


def test_disjoint_ranges_rejected():
    class Far(BadPort):
        def declare(self):
            return Declaration(np.array([0.6]), np.array([0.9]))

    with pytest.raises(NegotiationError, match="empty"):
        negotiate(Far(), model, case.y_max, case.u_max, [deg(0.3)])
