"""The target calculator: the admissible equilibrium nearest to the request, checked against
independent solutions (SLSQP over the equilibrium manifold, dense sampling)."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import ACTUATOR, CASE
from scipy.optimize import minimize

from actuator_node.core.error_sets import error_sets
from actuator_node.files import load_actuator
from controller_node.core.constraints import Limits, constraint_set
from controller_node.core.model import Plant
from controller_node.core.mpc.target import TargetCalculator, TargetError
from controller_node.core.rci.exact import maximal_rci
from controller_node.design.case import load_case
from protocol.casefile import Signal


def test_vehicle_target_is_the_landed_closed_form():
    case, act = load_case(CASE), load_actuator(ACTUATOR)
    model = case.plant.sampled(case.ts).incremental()
    du = case.du_max_list[2]
    e = error_sets(act, case.plant.A, case.plant.B, case.ts, du)
    C = maximal_rci(constraint_set(model, case.limits(), du, e.W_x, e.W_u), progress=False).C
    tc = TargetCalculator(model, C, case.references)
    e_dir = model.equilibrium(case.ref_index, 1.0)
    r_max = C.max_along(e_dir) * (1 - 1e-3)
    for r in (0.0, 0.1, 0.3, -0.2, -0.5):
        t = tc(np.array([r]))
        np.testing.assert_allclose(t.x_e, np.clip(r, -r_max, r_max) * e_dir, rtol=1e-12, atol=1e-15)
        assert t.reachable == (abs(r) <= r_max)
    (lo, hi), = tc.reachable_ranges()
    assert hi == pytest.approx(C.max_along(e_dir), rel=1e-12) and lo == pytest.approx(-hi, rel=1e-12)


def two_input_case():
    """Two coupled first-order tanks, two inputs, boxes on levels and inputs; nominal C (W = 0)."""
    A = np.array([[-0.2, 0.05], [0.1, -0.3]])
    B = np.array([[1.0, 0.3], [0.2, 0.8]])
    P = Plant.from_matrices(A, B, np.eye(2), None, state_names=("h1", "h2"), input_names=("q1", "q2"),
                            output_names=("y1", "y2"))
    model = P.sampled(0.5).incremental()
    lim = Limits.from_bounds(2, 2, 2, y_min=[-1.0, -1.0], y_max=[1.0, 2.0], u_min=[-0.3, -0.2], u_max=[0.5, 0.4])
    res = maximal_rci(constraint_set(model, lim, [0.2, 0.2]), progress=False)
    assert res.certified
    return model, res.C


def oracle(model, C, rows, w, rho, r, margin=1e-3):
    """SLSQP over (x, u) with the equilibrium equations and C shrunk by the margin about 0."""
    sp = model.sampled
    n_p = sp.plant.n
    E = np.hstack([sp.A_m - np.eye(n_p), sp.B_m])
    Su = np.hstack([np.zeros((model.m, n_p)), np.eye(model.m)])

    def f(x):
        return float(np.sum(w * (rows @ x - r) ** 2) + np.sum(rho * (Su @ x) ** 2))

    cons = [{"type": "eq", "fun": lambda x: E @ x},
            {"type": "ineq", "fun": lambda x: C.b * (1 - margin) - C.A @ x}]
    best = None
    for x0 in (np.zeros(model.n), np.ones(model.n) * 0.1):
        res = minimize(f, x0, constraints=cons, method="SLSQP", options={"ftol": 1e-14, "maxiter": 500})
        if res.success and (best is None or res.fun < best.fun):
            best = res
    return best.x


@pytest.mark.parametrize("request_", [(0.2, 0.1), (0.9, 1.5), (-2.0, 3.0), (5.0, -5.0)])
def test_two_input_target_matches_an_independent_solution(request_):
    model, C = two_input_case()
    sigs = [Signal("h1", "state", 0, np.zeros(1)), Signal("h2", "state", 1, np.zeros(1))]
    widths = {"h1": 2.0, "h2": 3.0, "q1": 0.8, "q2": 0.6}
    tc = TargetCalculator(model, C, sigs, widths=widths)
    r = np.array(request_)
    t = tc(r)
    x_ref = oracle(model, C, tc.Cs, tc.w, tc.rho, r)
    np.testing.assert_allclose(t.x_e, x_ref, atol=2e-5)
    # an equilibrium of (5), inside C
    sp = model.sampled
    np.testing.assert_allclose((sp.A_m - np.eye(2)) @ t.x_e[:2] + sp.B_m @ t.x_e[2:], 0.0, atol=1e-9)
    assert C.contains(t.x_e)
    inside = np.all(C.A @ x_ref <= C.b * (1 - 1e-3) + 1e-9) and np.allclose(tc.Cs @ x_ref, r, atol=1e-5)
    assert t.reachable == bool(inside)


def test_reachable_ranges_bound_every_sampled_equilibrium():
    model, C = two_input_case()
    sigs = [Signal("h1", "state", 0, np.zeros(1)), Signal("y2", "output", 1, np.zeros(1))]
    tc = TargetCalculator(model, C, sigs)
    ranges = tc.reachable_ranges()
    rng = np.random.default_rng(3)
    th = rng.uniform(-3, 3, size=(20000, tc.d))
    X = th @ tc.N.T
    ok = np.all(X @ C.A.T <= C.b, axis=1)
    assert ok.sum() > 100
    vals = X[ok] @ tc.Cs.T
    for j, (lo, hi) in enumerate(ranges):
        assert lo - 1e-9 <= vals[:, j].min() and vals[:, j].max() <= hi + 1e-9
        assert vals[:, j].max() > hi - 0.05 * (hi - lo)     # the LP's max is (nearly) attained


def test_a_signal_no_equilibrium_moves_is_refused():
    P = Plant.from_matrices([[-1.0, 0.0], [0.0, -1.0]], [[1.0], [0.0]], np.eye(2), None)
    model = P.sampled(0.1).incremental()
    lim = Limits.from_bounds(2, 2, 1, y_min=[-1, -1], y_max=[1, 1], u_min=[-1], u_max=[1])
    C = maximal_rci(constraint_set(model, lim, [0.5]), progress=False).C
    with pytest.raises(TargetError, match="reference x1"):
        TargetCalculator(model, C, [Signal("x1", "state", 1, np.zeros(1))])


def test_a_lifted_C_gives_the_same_ranges_and_targets():
    """The LP path (lifted C) agrees with the closed form; it once returned (-s_min, s_max)."""
    from controller_node.core.sets.lifted import as_lifted

    case, act = load_case(CASE), load_actuator(ACTUATOR)
    model = case.plant.sampled(case.ts).incremental()
    du = case.du_max_list[2]
    e = error_sets(act, case.plant.A, case.plant.B, case.ts, du)
    C = maximal_rci(constraint_set(model, case.limits(), du, e.W_x, e.W_u), progress=False).C
    a = TargetCalculator(model, C, case.references)
    b = TargetCalculator(model, as_lifted(C), case.references)
    np.testing.assert_allclose(b.reachable_ranges(), a.reachable_ranges(), rtol=1e-7)
    for r in (-0.5, -0.1, 0.2, 0.5):
        np.testing.assert_allclose(b(np.array([r])).x_e, a(np.array([r])).x_e, rtol=1e-6, atol=1e-9)


def test_holdable_targets_keep_the_state_in_C_with_no_step():
    """targets = "holdable": at the target, Delta u = 0 is admissible and x_e + w stays in C for
    every vertex w of W_x (so the loop can stay there whatever the actuator's error)."""
    import itertools

    case, act = load_case(CASE), load_actuator(ACTUATOR)
    model = case.plant.sampled(case.ts).incremental()
    du = case.du_max_list[4]
    e = error_sets(act, case.plant.A, case.plant.B, case.ts, du)
    cs = constraint_set(model, case.limits(), du, e.W_x, e.W_u)
    C = maximal_rci(cs, progress=False).C
    held = TargetCalculator(model, C, case.references, hold=cs)
    free = TargetCalculator(model, C, case.references)
    (lo_h, hi_h), = held.reachable_ranges()
    (lo_c, hi_c), = free.reachable_ranges()
    assert hi_h < hi_c and lo_h > lo_c            # W_x = (0.0297, 0.0401) costs reachable yaw rate
    t = held(np.array([1.0]))                     # far outside: the nearest holdable
    assert not t.reachable and t.values[0] == pytest.approx(hi_h * (1 - 1e-3), rel=1e-6)
    x = t.x_e
    assert cs.K.contains(np.concatenate([x, np.zeros(model.m)]))
    for signs in itertools.product((-1.0, 1.0), repeat=2):
        w = model.B_w @ (np.array(signs) * cs.W_x.half)
        assert C.contains(model.A @ x + w)
